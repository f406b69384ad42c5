//! Arbitrary bytes into the CAN, serial and COBS decoders.
#![no_main]
use libfuzzer_sys::fuzz_target;
use strider_runtime::protocol::{decode_can, decode_serial, CanFrame, SerialDecoder};

fuzz_target!(|data: &[u8]| {
    if let Some((&hi, rest)) = data.split_first() {
        let id = (((hi as u16) << 8) | rest.first().copied().unwrap_or(0) as u16) & 0x7ff;
        if let Some(f) = CanFrame::new(id, &rest[..rest.len().min(8)]) {
            let _ = decode_can(&f);
        }
    }
    let _ = decode_serial(data);
    let mut d = SerialDecoder::new();
    for &b in data {
        let _ = d.feed(b);
    }
});
