//! The iceoryx2 bus: one node per process, topics as publish-subscribe + event pairs.
//!
//! A publisher sends a sample and then notifies the event service of the same name; a consumer
//! attaches the [`Sub::listener`] to a WaitSet and sleeps until something arrives. Nothing spins.
//!
//! Isolation: every name (shared memory and files) starts with the bus prefix, taken from the
//! environment variable [`PREFIX_ENV`] (default [`DEFAULT_PREFIX`]). Tests give each run its own
//! prefix; the supervisor hands its prefix to every child.
//!
//! Safe overflow stays on: a slow or frozen subscriber loses its oldest samples, it never blocks a
//! publisher. Nodes and WaitSets use `SignalHandlingMode::Disabled`; signals are handled with
//! signal-hook in [`crate::shutdown`].

use core::fmt::Debug;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::clock;
use crate::topics::{EVENT_DATA, EVENT_NOTIFIER_DEAD, Topic};

/// Environment variable holding the bus prefix.
pub const PREFIX_ENV: &str = "EXO_BUS_PREFIX";
/// Prefix when [`PREFIX_ENV`] is unset.
pub const DEFAULT_PREFIX: &str = "exo_";

/// The error iceoryx2 (or the access check) gave, kept whole as the [`std::error::Error::source`]
/// of a [`BusError`].
pub type Cause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// A bus operation that failed, with the service it concerned and the error behind it as its
/// source (printed by `{:#}` / anyhow's chain, and reachable with `source()` for code that needs
/// the iceoryx2 error itself, e.g. `downcast_ref::<PublisherCreateError>()`).
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error(
        "bus prefix {prefix:?} is not usable as a file-name prefix (letters, digits, '_', '-', '.')"
    )]
    Prefix { prefix: String },
    #[error("cannot create the iceoryx2 node '{node}'")]
    Node {
        node: String,
        #[source]
        source: Cause,
    },
    #[error("{op} on service '{service}' failed")]
    Service {
        op: &'static str,
        service: String,
        #[source]
        source: Cause,
    },
}

fn svc_err(
    op: &'static str,
    service: &str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> BusError {
    BusError::Service {
        op,
        service: service.to_string(),
        source: Box::new(e),
    }
}

/// What a payload must be to travel on the bus.
pub trait Payload: Debug + ZeroCopySend + Copy + 'static {}
impl<T: Debug + ZeroCopySend + Copy + 'static> Payload for T {}

type Services<T> = (
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
    iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
);

/// One process's connection to the bus.
pub struct Bus {
    node: Node<ipc::Service>,
    prefix: String,
}

/// The prefix this process uses: [`PREFIX_ENV`] or [`DEFAULT_PREFIX`].
pub fn prefix_from_env() -> String {
    std::env::var(PREFIX_ENV)
        .ok()
        .filter(|p| !p.is_empty())
        .unwrap_or_else(|| DEFAULT_PREFIX.to_string())
}

/// The iceoryx2 configuration for a prefix.
pub fn config_for(prefix: &str) -> Result<Config, BusError> {
    let ok = !prefix.is_empty()
        && prefix.len() <= 64
        && prefix
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.');
    if !ok {
        return Err(BusError::Prefix {
            prefix: prefix.to_string(),
        });
    }
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|_| BusError::Prefix {
        prefix: prefix.to_string(),
    })?;
    Ok(config)
}

impl Bus {
    /// Joins the bus named by the environment's prefix as node `name`.
    pub fn open(name: &str) -> Result<Self, BusError> {
        Self::open_with_prefix(name, &prefix_from_env())
    }

    /// Joins the bus with an explicit prefix.
    pub fn open_with_prefix(name: &str, prefix: &str) -> Result<Self, BusError> {
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Warn);
        let config = config_for(prefix)?;
        let node_err = |e: Cause| BusError::Node {
            node: name.to_string(),
            source: e,
        };
        let node_name = NodeName::new(name).map_err(|e| node_err(Box::new(e)))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| node_err(Box::new(e)))?;
        crate::access::restrict_bus_segments(prefix).map_err(|e| node_err(Box::new(e)))?;
        Ok(Self {
            node,
            prefix: prefix.to_string(),
        })
    }

    /// The prefix of this bus.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The underlying iceoryx2 node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn services<T: Payload>(&self, topic: &Topic<T>) -> Result<Services<T>, BusError> {
        let name: ServiceName = topic
            .name
            .try_into()
            .map_err(|e| svc_err("name", topic.name, e))?;
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(topic.max_buffer)
            .history_size(topic.history)
            .max_publishers(topic.max_publishers)
            .max_subscribers(topic.max_subscribers)
            .max_nodes(topic.max_publishers + topic.max_subscribers)
            .open_or_create()
            .map_err(|e| svc_err("open publish-subscribe", topic.name, e))?;
        let event_name: ServiceName = topic
            .event
            .try_into()
            .map_err(|e| svc_err("name", topic.event, e))?;
        // A shared event service serves every topic that notifies it: size it for two.
        let share = if topic.event == topic.name { 1 } else { 2 };
        let event = self
            .node
            .service_builder(&event_name)
            .event()
            .max_notifiers(topic.max_publishers * share)
            .max_listeners(topic.max_subscribers * share)
            .max_nodes((topic.max_publishers + topic.max_subscribers) * share)
            .notifier_dead_event(EventId::new(EVENT_NOTIFIER_DEAD))
            .open_or_create()
            .map_err(|e| svc_err("open event", topic.event, e))?;
        Ok((pubsub, event))
    }

    /// A publisher on `topic`.
    pub fn publisher<T: Payload>(&self, topic: &Topic<T>) -> Result<Pub<T>, BusError> {
        let (pubsub, event) = self.services(topic)?;
        let publisher = pubsub
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(|e| svc_err("create publisher", topic.name, e))?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_DATA))
            .create()
            .map_err(|e| svc_err("create notifier", topic.name, e))?;
        Ok(Pub {
            publisher,
            notifier,
            name: topic.name,
        })
    }

    /// A control-path subscriber on `topic` with the topic's buffer.
    pub fn subscriber<T: Payload>(&self, topic: &Topic<T>) -> Result<Sub<T>, BusError> {
        self.subscriber_with_buffer(topic, topic.buffer)
    }

    /// A control-path subscriber that first receives up to `history` of the samples the
    /// service keeps (at most [`Topic::history`]); iceoryx2 delivers them with the next sample
    /// the publisher sends after this subscriber connected.
    pub fn subscriber_with_history<T: Payload>(
        &self,
        topic: &Topic<T>,
        history: usize,
    ) -> Result<Sub<T>, BusError> {
        let history = history.min(topic.history);
        self.subscriber_built(topic, topic.buffer.max(history), history)
    }

    /// A read-only observer (latency-probe, recorder, console): a subscriber with its own
    /// buffer. With safe overflow an observer that falls behind loses its oldest samples; it
    /// never slows a publisher.
    pub fn observer<T: Payload>(
        &self,
        topic: &Topic<T>,
        buffer: usize,
    ) -> Result<Sub<T>, BusError> {
        self.subscriber_with_buffer(topic, buffer.clamp(1, topic.max_buffer))
    }

    fn subscriber_with_buffer<T: Payload>(
        &self,
        topic: &Topic<T>,
        buffer: usize,
    ) -> Result<Sub<T>, BusError> {
        self.subscriber_built(topic, buffer, 0)
    }

    fn subscriber_built<T: Payload>(
        &self,
        topic: &Topic<T>,
        buffer: usize,
        history: usize,
    ) -> Result<Sub<T>, BusError> {
        let (pubsub, event) = self.services(topic)?;
        let subscriber = pubsub
            .subscriber_builder()
            .buffer_size(buffer)
            .history_request(history)
            .create()
            .map_err(|e| svc_err("create subscriber", topic.name, e))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| svc_err("create listener", topic.name, e))?;
        Ok(Sub {
            subscriber,
            listener,
            name: topic.name,
            died: core::cell::Cell::new(0),
        })
    }
}

/// A WaitSet that leaves signals to [`crate::shutdown`].
pub fn waitset() -> Result<WaitSet<ipc::Service>, BusError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| svc_err("create waitset", "-", e))
}

/// A WaitSet on the listeners of several inputs: [`AnyOf::wait`] returns when any of them is
/// notified or the timeout passes. The WaitSet and the subscribers belong to the caller (the
/// attachments borrow them).
pub struct AnyOf<'w> {
    ws: &'w WaitSet<ipc::Service>,
    _guards: Vec<iceoryx2::waitset::WaitSetGuard<'w, 'w, ipc::Service>>,
}

impl<'w> AnyOf<'w> {
    /// Attaches `listeners` ([`Sub::listener`]) to `ws` (from [`waitset`]).
    pub fn attach(
        ws: &'w WaitSet<ipc::Service>,
        listeners: &[&'w Listener<ipc::Service>],
    ) -> Result<Self, BusError> {
        let guards = listeners
            .iter()
            .map(|l| {
                ws.attach_notification(*l)
                    .map_err(|e| svc_err("attach a listener to", "the waitset", e))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            ws,
            _guards: guards,
        })
    }

    /// Sleeps until a listener is notified or `timeout` passes. The notifications stay
    /// pending: the inputs' `drain` takes them.
    pub fn wait(&self, timeout: core::time::Duration) -> Result<(), BusError> {
        self.ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map(|_| ())
            .map_err(|e| svc_err("wait on", "the waitset", e))
    }
}

/// Publishing end of a topic.
pub struct Pub<T: Payload> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    name: &'static str,
}

impl<T: Payload> Pub<T> {
    /// Sends `value` and wakes the subscribers. Does not allocate.
    pub fn send(&self, value: T) -> Result<(), BusError> {
        self.send_stamped(value, |_, _| {})
    }

    /// Sends `value`; `stamp` is called with the sample in shared memory and the current
    /// CLOCK_MONOTONIC time as the last write before the send, so publish stamps exclude the
    /// copy.
    pub fn send_stamped(&self, value: T, stamp: impl FnOnce(&mut T, u64)) -> Result<(), BusError> {
        self.send_stamped_quiet(value, stamp)?;
        self.notify()
    }

    /// Like [`Pub::send_stamped`] without waking the subscribers: for a burst of samples, send
    /// them all and then [`Pub::notify`] once.
    pub fn send_stamped_quiet(
        &self,
        value: T,
        stamp: impl FnOnce(&mut T, u64),
    ) -> Result<(), BusError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| svc_err("loan", self.name, e))?;
        let mut sample = sample.write_payload(value);
        stamp(sample.payload_mut(), clock::now_ns());
        sample.send().map_err(|e| svc_err("send", self.name, e))?;
        Ok(())
    }

    /// Connects subscribers that joined since the last send and hands them the service's
    /// history, without sending anything: for a rare publisher (the control state) whose late
    /// joiners must not wait for the next change.
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(|e| svc_err("update connections", self.name, e))
    }

    /// Wakes the subscribers.
    pub fn notify(&self) -> Result<(), BusError> {
        self.notifier
            .notify()
            .map_err(|e| svc_err("notify", self.name, e))?;
        Ok(())
    }

    /// The service name.
    pub fn name(&self) -> &'static str {
        self.name
    }
}

/// What [`Sub::drain`] saw besides the samples.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Drained {
    /// Samples handed to the callback.
    pub samples: usize,
    /// Times iceoryx2 reported that a publisher's process died.
    pub publishers_died: u64,
}

/// Receiving end of a topic.
pub struct Sub<T: Payload> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    name: &'static str,
    died: core::cell::Cell<u64>,
}

impl<T: Payload> Sub<T> {
    /// The listener to attach to a WaitSet.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Sleeps until a publisher notifies or `timeout` passes (a signal also ends the wait).
    /// For a process with one input this is the whole event loop; it takes no WaitSet.
    pub fn wait(&self, timeout: core::time::Duration) -> Result<(), BusError> {
        let died = &self.died;
        match self.listener.timed_wait(
            |ev| {
                if ev.id.as_value() == EVENT_NOTIFIER_DEAD {
                    died.set(died.get() + ev.count);
                }
            },
            timeout,
        ) {
            Ok(_) => Ok(()),
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(svc_err("wait", self.name, e)),
        }
    }

    /// Clears pending notifications and hands every waiting sample to `f`, oldest first.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<Drained, BusError> {
        let mut out = Drained::default();
        self.listener
            .try_wait(|ev| {
                if ev.id.as_value() == EVENT_NOTIFIER_DEAD {
                    out.publishers_died += ev.count;
                }
            })
            .map_err(|e| svc_err("listen", self.name, e))?;
        out.publishers_died += self.died.replace(0);
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| svc_err("receive", self.name, e))?
        {
            f(sample.payload());
            out.samples += 1;
        }
        Ok(out)
    }

    /// Takes one waiting sample without touching the notifications.
    pub fn try_receive(&self) -> Result<Option<T>, BusError> {
        Ok(self
            .subscriber
            .receive()
            .map_err(|e| svc_err("receive", self.name, e))?
            .map(|s| *s.payload()))
    }

    /// The service name.
    pub fn name(&self) -> &'static str {
        self.name
    }
}

/// Files of the bus `prefix` in shared memory and in iceoryx2's directory (`/dev/shm`,
/// `/tmp/iceoryx2`), sorted.
pub fn bus_files(prefix: &str) -> Vec<std::path::PathBuf> {
    use std::path::{Path, PathBuf};
    fn walk(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                found.push(p.clone());
            }
            if p.is_dir() {
                walk(&p, prefix, found);
            }
        }
    }
    let mut found = Vec::new();
    walk(Path::new("/dev/shm"), prefix, &mut found);
    walk(Path::new("/tmp/iceoryx2"), prefix, &mut found);
    found.sort();
    found
}

/// Removes the files of bus `prefix` ([`bus_files`]), node directories included; returns those
/// that could not be removed. Only once every process of the bus is gone (and its dead nodes
/// were cleaned through iceoryx2): never delete the files of a live node by hand.
pub fn remove_bus_files(prefix: &str) -> Vec<std::path::PathBuf> {
    let mut left = Vec::new();
    for p in bus_files(prefix) {
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        match r {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => left.push(p),
            _ => {
                // A node's directory is named by its id, not the prefix: once its files are
                // gone, remove it too (remove_dir refuses a directory that is not empty).
                if let Some(dir) = p.parent().filter(|d| d.starts_with("/tmp/iceoryx2/nodes/")) {
                    let _ = std::fs::remove_dir(dir);
                }
            }
        }
    }
    left
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn bus_error_flattened_the_iceoryx2_error_into_a_string() {
        // a node name longer than iceoryx2 allows: the error is iceoryx2's, kept as the source
        let name = "n".repeat(iceoryx2::prelude::NodeName::max_len() + 1);
        let Err(e) = Bus::open_with_prefix(&name, "exo_bus_error_test_") else {
            panic!("a node name of {} characters was accepted", name.len());
        };
        assert!(matches!(e, BusError::Node { .. }), "{e:?}");
        let source = e
            .source()
            .expect("the iceoryx2 error is kept as the source");
        assert!(!source.to_string().is_empty());
    }
}
