//! Any bytes, as a datagram and as a stream, through the whole pure ingest path (MAVLink 1/2
//! splitting and CRC, the native frame, message mapping, assembly, resampling). It must not
//! panic, must count the datagram, and may only emit finite, time-ordered samples.
#![no_main]

use damage_monitor::ingest::{Continuity, Counters, Pipeline, decode_native};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut p = Pipeline::new(1, 200.0, 0.5, 0.25);
    let mut last: Option<f64> = None;
    let mut check = |t: f64, s: &[f64; 13], c: Continuity| {
        assert!(t.is_finite() && s.iter().all(|v| v.is_finite()));
        if c == Continuity::Continuous
            && let Some(l) = last
        {
            assert!(t > l);
        }
        last = Some(t);
    };
    // The whole input as one datagram, then cut into 97-byte datagrams.
    for d in std::iter::once(data).chain(data.chunks(97)) {
        p.datagram(d, |_| {}, &mut check);
    }
    let used = p.stream(data, |_| {}, &mut check);
    assert!(used <= data.len());
    let mut c = Counters::default();
    let _ = decode_native(data, &mut c);
    assert_eq!(c.datagrams, 1);
});
