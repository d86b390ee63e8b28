//! The bus wrappers against real iceoryx2 shared memory, on a prefix of this test's own.

use std::time::Duration;

use bytemuck::Zeroable;
use exo_shared::bus::{Bus, config_for};
use exo_shared::payload::Frame;
use exo_shared::topics;

#[test]
fn publish_wake_and_drain_in_order() {
    let p = exo_testkit::BusPrefix::new();
    let bus = Bus::open_with_prefix("bus-test", p.as_str()).unwrap();
    let sub = bus.subscriber(&topics::FRAMES).unwrap();
    let obs = bus.observer(&topics::FRAMES, 4).unwrap();
    let publ = bus.publisher(&topics::FRAMES).unwrap();
    for i in 0..10u64 {
        let mut f = Frame::zeroed();
        f.index = i;
        publ.send_stamped(f, |f, t| f.t_pub_ns = t).unwrap();
    }
    sub.wait(Duration::from_millis(100)).unwrap();
    let mut got = vec![];
    let d = sub.drain(|f| got.push((f.index, f.t_pub_ns))).unwrap();
    assert_eq!(d.samples, 10);
    assert_eq!(
        got.iter().map(|g| g.0).collect::<Vec<_>>(),
        (0..10).collect::<Vec<_>>()
    );
    assert!(got.iter().all(|g| g.1 > 0), "publish stamp set");
    // the observer's small buffer kept only the newest samples: it lost the old ones and
    // the publisher was never blocked
    let mut seen = vec![];
    obs.drain(|f| seen.push(f.index)).unwrap();
    assert_eq!(seen, vec![6, 7, 8, 9]);
    drop((sub, obs, publ, bus));
}

#[test]
fn bad_prefix_is_refused() {
    assert!(config_for("").is_err());
    assert!(config_for("a/b").is_err());
    assert!(config_for("ok_1.x-").is_ok());
    let e = Bus::open_with_prefix("x", "bad prefix")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("bad prefix"), "{e}");
}

#[test]
fn any_of_wakes_on_either_input_and_times_out_without_one() {
    use exo_shared::bus::{AnyOf, waitset};
    use exo_shared::payload::Control;
    let p = exo_testkit::BusPrefix::new();
    {
        let bus = Bus::open_with_prefix("any-of-test", p.as_str()).unwrap();
        let frames = bus.subscriber(&topics::FRAMES).unwrap();
        let control = bus.subscriber(&topics::CONTROL).unwrap();
        let to_control = bus.publisher(&topics::CONTROL).unwrap();
        let ws = waitset().unwrap();
        let inputs = AnyOf::attach(&ws, &[frames.listener(), control.listener()]).unwrap();
        // nothing sent: the whole timeout passes
        let t = std::time::Instant::now();
        inputs.wait(Duration::from_millis(30)).unwrap();
        assert!(
            t.elapsed() >= Duration::from_millis(25),
            "{:?}",
            t.elapsed()
        );
        // the second input's notification wakes it long before the timeout, and stays for drain
        to_control.send(Control::zeroed()).unwrap();
        let t = std::time::Instant::now();
        inputs.wait(Duration::from_secs(5)).unwrap();
        assert!(t.elapsed() < Duration::from_secs(4), "{:?}", t.elapsed());
        assert_eq!(control.drain(|_| {}).unwrap().samples, 1);
    }
}
