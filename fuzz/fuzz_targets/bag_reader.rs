//! Reads arbitrary bytes as a bag: must never panic, and once the stream has ended it stays
//! ended.
#![no_main]

use libfuzzer_sys::fuzz_target;
use owas::bag::BagReader;

fuzz_target!(|data: &[u8]| {
    let mut reader =
        BagReader::from_reader(std::io::Cursor::new(data), std::path::Path::new("fuzz"));
    for item in reader.by_ref() {
        let _ = item;
    }
    assert!(reader.next().is_none(), "reader yielded after its end");
});
