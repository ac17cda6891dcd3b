//! Decodes arbitrary bytes as every message type: must never panic, and whatever decodes must
//! re-encode and decode to the same value.
#![no_main]

use libfuzzer_sys::fuzz_target;
use owas::msg::{
    cdr, ActionSegment, ActionSegmentation, FrameAction, FrameLabel, Header, Object, Objects,
    Point, RosMessage, Skeleton, Time,
};

fn check<M>(data: &[u8])
where
    M: RosMessage + std::fmt::Debug,
{
    if let Ok(m) = cdr::decode::<M>(data) {
        let bytes = cdr::encode(&m).expect("a decoded message must encode");
        let again: M = cdr::decode(&bytes).expect("an encoded message must decode");
        // NaN payloads compare unequal; compare the encodings instead.
        assert_eq!(cdr::encode(&again).expect("encode"), bytes);
    }
}

fuzz_target!(|data: &[u8]| {
    check::<Time>(data);
    check::<Header>(data);
    check::<Point>(data);
    check::<Skeleton>(data);
    check::<Object>(data);
    check::<Objects>(data);
    check::<FrameAction>(data);
    check::<ActionSegmentation>(data);
    check::<FrameLabel>(data);
    check::<ActionSegment>(data);
});
