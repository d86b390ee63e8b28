//! A small HTTP/1.1 server side on std: parse one request, write one response.
//!
//! Enough for the console and nothing more: a request line, headers, a body with
//! `Content-Length` (no chunked bodies), one request per connection (`Connection: close`), and
//! the head of a server-sent-events stream. Every malformed request gets a [`HttpError`] with
//! the status to answer and a message naming what was wrong and what was expected.

use std::io::{BufRead, Read, Write};
use std::net::IpAddr;

/// Longest request head (request line and headers).
pub const MAX_HEAD: usize = 16 * 1024;
/// Longest request body (a swap request is a model path).
pub const MAX_BODY: usize = 64 * 1024;

/// One parsed request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// `GET`, `POST`, …
    pub method: String,
    /// The path without the query (`/api/estop`).
    pub path: String,
    /// The query after `?`, if any.
    pub query: Option<String>,
    /// Header names lower-cased, values trimmed, in order.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Request {
    /// The first header called `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// A request that cannot be served.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// The peer closed the connection before sending anything (not worth an answer).
    #[error("connection closed before a request")]
    Closed,
    /// Reading failed (timeout, reset); nothing useful can be answered.
    #[error("reading the request: {0}")]
    Io(#[from] std::io::Error),
    /// A malformed or refused request: answer `status` with `message`.
    #[error("{message}")]
    Status { status: u16, message: String },
}

impl HttpError {
    pub fn status(status: u16, message: impl Into<String>) -> Self {
        Self::Status {
            status,
            message: message.into(),
        }
    }

    fn bad(message: impl Into<String>) -> Self {
        Self::status(400, message)
    }
}

/// Reads one request: the head (at most [`MAX_HEAD`] bytes) and a `Content-Length` body (at
/// most [`MAX_BODY`]).
pub fn read_request(r: &mut impl BufRead) -> Result<Request, HttpError> {
    let mut head_len = 0usize;
    let mut line = Vec::new();
    // Request line (RFC 9112 allows empty lines before it).
    let request_line = loop {
        line.clear();
        let n = read_line(r, &mut line, &mut head_len)?;
        if n == 0 {
            return Err(if head_len == 0 {
                HttpError::Closed
            } else {
                HttpError::bad("the request ended before its request line")
            });
        }
        let l = trim_eol(&line);
        if !l.is_empty() {
            break text(l, "the request line")?.to_string();
        }
    };
    let parts: Vec<&str> = request_line.split(' ').collect();
    let [method, target, version] = parts[..] else {
        return Err(HttpError::bad(format!(
            "malformed request line {request_line:?}: expected `METHOD /path HTTP/1.1`"
        )));
    };
    if method.is_empty() || !method.bytes().all(|b| b.is_ascii_uppercase()) {
        return Err(HttpError::bad(format!(
            "malformed request line {request_line:?}: the method {method:?} is not an upper-case \
             token like GET or POST"
        )));
    }
    if !target.starts_with('/') {
        return Err(HttpError::bad(format!(
            "malformed request line {request_line:?}: the target {target:?} does not start with '/'"
        )));
    }
    if version != "HTTP/1.1" && version != "HTTP/1.0" {
        return Err(HttpError::status(
            505,
            format!("unsupported protocol version {version:?}: expected HTTP/1.1 or HTTP/1.0"),
        ));
    }
    let (path, query) = match target.split_once('?') {
        Some((p, q)) => (p.to_string(), Some(q.to_string())),
        None => (target.to_string(), None),
    };

    let mut headers = Vec::new();
    loop {
        line.clear();
        let n = read_line(r, &mut line, &mut head_len)?;
        if n == 0 {
            return Err(HttpError::bad(
                "the request ended inside its headers (expected an empty line after them)",
            ));
        }
        let l = trim_eol(&line);
        if l.is_empty() {
            break;
        }
        let l = text(l, "a header line")?;
        let Some((name, value)) = l.split_once(':') else {
            return Err(HttpError::bad(format!(
                "malformed header line {l:?}: expected `Name: value`"
            )));
        };
        if name.is_empty() || !name.bytes().all(is_token_byte) {
            return Err(HttpError::bad(format!(
                "malformed header line {l:?}: {name:?} is not a header name"
            )));
        }
        headers.push((name.to_ascii_lowercase(), value.trim().to_string()));
    }

    let mut req = Request {
        method: method.to_string(),
        path,
        query,
        headers,
        body: Vec::new(),
    };
    if req.header("transfer-encoding").is_some() {
        return Err(HttpError::bad(
            "Transfer-Encoding bodies are not supported: send the body with Content-Length",
        ));
    }
    let lengths: Vec<&str> = req
        .headers
        .iter()
        .filter(|(n, _)| n == "content-length")
        .map(|(_, v)| v.as_str())
        .collect();
    let length = match lengths[..] {
        [] => 0,
        [v] => v.parse::<u64>().map_err(|_| {
            HttpError::bad(format!(
                "Content-Length {v:?} is not a number of bytes (expected digits, e.g. 42)"
            ))
        })?,
        _ => return Err(HttpError::bad("more than one Content-Length header")),
    };
    if length > MAX_BODY as u64 {
        return Err(HttpError::status(
            413,
            format!("body of {length} bytes is larger than the {MAX_BODY} bytes accepted"),
        ));
    }
    let mut body = vec![0u8; length as usize];
    r.read_exact(&mut body).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            HttpError::bad(format!(
                "the body ended before the {length} bytes its Content-Length announced"
            ))
        } else {
            HttpError::Io(e)
        }
    })?;
    req.body = body;
    Ok(req)
}

fn read_line(
    r: &mut impl BufRead,
    line: &mut Vec<u8>,
    head_len: &mut usize,
) -> Result<usize, HttpError> {
    let budget = MAX_HEAD.saturating_sub(*head_len);
    let n = r.take(budget as u64 + 1).read_until(b'\n', line)?;
    *head_len += n;
    if *head_len > MAX_HEAD {
        return Err(HttpError::status(
            431,
            format!("request head larger than the {MAX_HEAD} bytes accepted"),
        ));
    }
    if n > 0 && !line.ends_with(b"\n") {
        return Err(HttpError::bad("the request ended in the middle of a line"));
    }
    Ok(n)
}

fn trim_eol(l: &[u8]) -> &[u8] {
    let l = l.strip_suffix(b"\n").unwrap_or(l);
    l.strip_suffix(b"\r").unwrap_or(l)
}

fn text<'a>(l: &'a [u8], what: &str) -> Result<&'a str, HttpError> {
    let s = std::str::from_utf8(l).map_err(|e| {
        HttpError::bad(format!(
            "{what} is not UTF-8 (invalid byte at offset {})",
            e.valid_up_to()
        ))
    })?;
    if let Some(c) = s.chars().find(|c| c.is_control() && *c != '\t') {
        return Err(HttpError::bad(format!(
            "{what} {s:?} holds the control character {c:?}"
        )));
    }
    Ok(s)
}

fn is_token_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b"!#$%&'*+-.^_`|~".contains(&b)
}

/// Whether a `Host` header names this machine in a way a DNS-rebinding page cannot: an IP
/// literal, `localhost`, or one of `allowed` (case-insensitive). The port is ignored.
pub fn host_allowed(host: &str, allowed: &[String]) -> bool {
    let name = if let Some(rest) = host.strip_prefix('[') {
        // [v6]:port
        match rest.split_once(']') {
            Some((ip, _)) => return ip.parse::<IpAddr>().is_ok(),
            None => return false,
        }
    } else {
        host.rsplit_once(':').map_or(host, |(h, _)| h)
    };
    name.parse::<IpAddr>().is_ok()
        || name.eq_ignore_ascii_case("localhost")
        || allowed.iter().any(|a| a.eq_ignore_ascii_case(name))
}

/// Whether an `Origin` header (sent by browsers with every POST) is the page's own origin, i.e.
/// `http://` followed by the request's `Host`.
pub fn same_origin(origin: &str, host: Option<&str>) -> bool {
    match (origin.strip_prefix("http://"), host) {
        (Some(o), Some(h)) => o.eq_ignore_ascii_case(h),
        _ => false,
    }
}

/// One response, written with `Connection: close`.
#[derive(Debug, Clone, PartialEq)]
pub struct Response {
    pub status: u16,
    pub content_type: &'static str,
    pub body: Vec<u8>,
    /// Extra headers (`Allow` of a 405).
    pub headers: Vec<(&'static str, String)>,
}

impl Response {
    pub fn new(status: u16, content_type: &'static str, body: impl Into<Vec<u8>>) -> Self {
        Self {
            status,
            content_type,
            body: body.into(),
            headers: Vec::new(),
        }
    }

    /// A JSON body.
    pub fn json(status: u16, value: &impl serde::Serialize) -> Self {
        let body = serde_json::to_vec(value).expect("console JSON serialises");
        Self::new(status, "application/json", body)
    }

    /// An error as `{"ok":false,"message":…}` (the shape of the supervisor's answers).
    pub fn error(status: u16, message: impl Into<String>) -> Self {
        Self::json(
            status,
            &serde_json::json!({ "ok": false, "message": message.into() }),
        )
    }

    pub fn with_header(mut self, name: &'static str, value: impl Into<String>) -> Self {
        self.headers.push((name, value.into()));
        self
    }

    /// Writes status line, headers and body.
    pub fn write_to(&self, w: &mut impl Write) -> std::io::Result<()> {
        let mut head = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n",
            self.status,
            reason(self.status),
            self.content_type,
            self.body.len()
        );
        for (n, v) in &self.headers {
            head.push_str(&format!("{n}: {v}\r\n"));
        }
        head.push_str("\r\n");
        w.write_all(head.as_bytes())?;
        w.write_all(&self.body)?;
        w.flush()
    }
}

/// The head of a server-sent-events stream, with the client's reconnect delay.
pub const SSE_HEAD: &str = "HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\nConnection: close\r\nX-Accel-Buffering: no\r\n\r\nretry: 1000\n\n";

/// One server-sent event; `data` must not contain a newline (compact JSON does not).
pub fn sse_event(event: &str, data: &str) -> String {
    debug_assert!(!data.contains('\n'));
    format!("event: {event}\ndata: {data}\n\n")
}

/// The reason phrase of the statuses the console uses.
pub fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        409 => "Conflict",
        413 => "Content Too Large",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        505 => "HTTP Version Not Supported",
        _ => "",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(raw: &[u8]) -> Result<Request, HttpError> {
        read_request(&mut std::io::BufReader::new(raw))
    }

    fn status_of(raw: &[u8]) -> (u16, String) {
        match parse(raw) {
            Err(HttpError::Status { status, message }) => (status, message),
            other => panic!("expected an error status, got {other:?}"),
        }
    }

    #[test]
    fn a_post_with_a_body_and_a_query_parses() {
        let r = parse(
            b"POST /api/swap?x=1 HTTP/1.1\r\nHost: 127.0.0.1:8088\r\nContent-Type: application/json\r\nContent-Length: 13\r\n\r\n{\"model\":\"m\"}",
        )
        .unwrap();
        assert_eq!(r.method, "POST");
        assert_eq!(r.path, "/api/swap");
        assert_eq!(r.query.as_deref(), Some("x=1"));
        assert_eq!(r.header("HOST"), Some("127.0.0.1:8088"));
        assert_eq!(r.header("content-type"), Some("application/json"));
        assert_eq!(r.body, b"{\"model\":\"m\"}");
    }

    #[test]
    fn bare_newlines_and_leading_empty_lines_are_accepted() {
        let r = parse(b"\r\nGET / HTTP/1.0\nHost: x\n\n").unwrap();
        assert_eq!((r.method.as_str(), r.path.as_str()), ("GET", "/"));
        assert!(r.body.is_empty());
    }

    #[test]
    fn an_empty_connection_is_closed_not_an_error_answer() {
        assert!(matches!(parse(b""), Err(HttpError::Closed)));
    }

    #[test]
    fn malformed_requests_get_400_with_what_was_expected() {
        let (s, m) = status_of(b"GET /\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("METHOD /path HTTP/1.1"), "{m}");
        let (s, m) = status_of(b"get / HTTP/1.1\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("\"get\""), "{m}");
        let (s, m) = status_of(b"GET index.html HTTP/1.1\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("does not start with '/'"), "{m}");
        let (s, m) = status_of(b"GET / HTTP/1.1\r\nno colon here\r\n\r\n");
        assert_eq!(s, 400);
        assert!(
            m.contains("no colon here") && m.contains("Name: value"),
            "{m}"
        );
        let (s, m) = status_of(b"GET / HTTP/1.1\r\nBad Name: v\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("\"Bad Name\""), "{m}");
        let (s, m) = status_of(b"POST / HTTP/1.1\r\nContent-Length: ten\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("\"ten\"") && m.contains("digits"), "{m}");
        let (s, m) = status_of(b"POST / HTTP/1.1\r\nContent-Length: 10\r\n\r\nabc");
        assert_eq!(s, 400);
        assert!(m.contains("10 bytes"), "{m}");
        let (s, m) = status_of(b"POST / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("Content-Length"), "{m}");
        let (s, _) =
            status_of(b"POST / HTTP/1.1\r\nContent-Length: 1\r\nContent-Length: 2\r\n\r\n");
        assert_eq!(s, 400);
        let (s, m) = status_of(b"GET / HTTP/1.1\r\nHost: x");
        assert_eq!(s, 400);
        assert!(m.contains("middle of a line"), "{m}");
        let (s, m) = status_of(b"GET / HTTP/1.1\r\nX: \xff\xfe\r\n\r\n");
        assert_eq!(s, 400);
        assert!(m.contains("not UTF-8") && m.contains("offset 3"), "{m}");
        let (s, _) = status_of(b"GET / HTTP/2.0\r\n\r\n");
        assert_eq!(s, 505);
    }

    #[test]
    fn oversized_heads_and_bodies_are_refused_before_reading_them() {
        let mut raw = b"GET / HTTP/1.1\r\nX: ".to_vec();
        raw.extend(std::iter::repeat_n(b'a', MAX_HEAD));
        raw.extend_from_slice(b"\r\n\r\n");
        assert_eq!(status_of(&raw).0, 431);
        let raw = format!(
            "POST / HTTP/1.1\r\nContent-Length: {}\r\n\r\n",
            MAX_BODY + 1
        );
        let (s, m) = status_of(raw.as_bytes());
        assert_eq!(s, 413);
        assert!(m.contains(&MAX_BODY.to_string()), "{m}");
    }

    #[test]
    fn hosts_and_origins() {
        let none: Vec<String> = vec![];
        assert!(host_allowed("127.0.0.1:8088", &none));
        assert!(host_allowed("localhost:1", &none));
        assert!(host_allowed("[::1]:8088", &none));
        assert!(host_allowed("10.0.0.5", &none));
        assert!(!host_allowed("evil.example:8088", &none));
        assert!(host_allowed("Exo-Lab:8088", &["exo-lab".to_string()]));
        assert!(same_origin("http://127.0.0.1:8088", Some("127.0.0.1:8088")));
        assert!(!same_origin("http://evil.example", Some("127.0.0.1:8088")));
        assert!(!same_origin("null", Some("127.0.0.1:8088")));
        assert!(!same_origin("http://127.0.0.1:8088", None));
    }

    #[test]
    fn responses_carry_length_and_close() {
        let mut out = Vec::new();
        Response::error(404, "no page /x")
            .with_header("X-A", "b")
            .write_to(&mut out)
            .unwrap();
        let s = String::from_utf8(out).unwrap();
        assert!(s.starts_with("HTTP/1.1 404 Not Found\r\n"), "{s}");
        assert!(s.contains("Content-Length: 35\r\n"), "{s}");
        assert!(s.contains("Connection: close\r\n"), "{s}");
        assert!(s.contains("X-A: b\r\n"), "{s}");
        assert!(
            s.ends_with("\r\n\r\n{\"message\":\"no page /x\",\"ok\":false}"),
            "{s}"
        );
        assert_eq!(sse_event("snapshot", "{}"), "event: snapshot\ndata: {}\n\n");
    }
}
