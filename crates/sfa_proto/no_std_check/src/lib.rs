//! A pump firmware's use of `sfa_proto`, reduced to what proves it builds there: `#![no_std]`,
//! no `alloc`, and a panic handler of its own.

// If `sfa_proto` (or anything it depends on) used `std`, `cargo check -p sfa_proto_no_std_check`
// would fail with a duplicate `panic_impl` lang item; if it used `alloc`, with an unresolved crate.
// `.ci/run` runs that check.

#![no_std]

use core::panic::PanicInfo;

use sfa_proto::{
    encode_sample, DecodeError, Frame, FrameDecoder, Message, PerChannel, SampleFrame, MAX_WIRE_LEN,
};

#[panic_handler]
fn panic(_info: &PanicInfo) -> ! {
    loop {}
}

/// One device step: feed the received bytes to the decoder, count the host's commands, and
/// encode the SAMPLE to send back into `out`. Returns the SAMPLE's length on the wire.
pub fn device_step(
    decoder: &mut FrameDecoder,
    received: &[u8],
    sample: &SampleFrame,
    seq: u8,
    out: &mut [u8; MAX_WIRE_LEN],
) -> (u32, usize) {
    let mut commands = 0u32;
    for &byte in received {
        if let Some(result) = decoder.push(byte) {
            let frame: Result<Frame, DecodeError> = result;
            if let Ok(Frame {
                message: Message::SetFlow { .. } | Message::Stop,
                ..
            }) = frame
            {
                commands += 1;
            }
        }
    }
    let len = encode_sample(seq, sample, out).unwrap_or(0);
    (commands, len)
}

/// A flow command for `channels` pumps, as firmware would build one for a self-test.
pub fn flow_of(flow_ul_s: &[i16]) -> Option<PerChannel<i16>> {
    PerChannel::from_slice(flow_ul_s)
}
