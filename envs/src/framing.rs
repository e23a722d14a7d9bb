//! Length-prefixed MessagePack frames over a byte stream (the worker's pipes).
//!
//! A frame is a little-endian u32 body length followed by the body, a MessagePack map
//! (named fields, so a decode error names the field that is wrong).

use std::io::{self, Read, Write};

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Serialize};

/// Refuse absurd lengths from a corrupt stream instead of allocating them.
const MAX_FRAME_BYTES: usize = 256 << 20;

pub fn write_frame<W: Write, T: Serialize>(w: &mut W, msg: &T) -> Result<()> {
    let body = rmp_serde::to_vec_named(msg).context("encoding a worker message")?;
    w.write_all(&(body.len() as u32).to_le_bytes())?;
    w.write_all(&body)?;
    w.flush()?;
    Ok(())
}

/// Reads one frame; `Ok(None)` at a clean end of stream (the peer closed between frames).
pub fn read_frame<R: Read, T: DeserializeOwned>(r: &mut R) -> Result<Option<T>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e.into()),
    }
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME_BYTES {
        bail!("frame of {len} bytes exceeds the {MAX_FRAME_BYTES}-byte limit: the stream is corrupt");
    }
    let mut body = vec![0u8; len];
    r.read_exact(&mut body).context("stream ended inside a frame")?;
    let msg = rmp_serde::from_slice(&body).context("decoding a worker message")?;
    Ok(Some(msg))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{StepActions, StepRequest, ToWorker};

    #[test]
    fn frames_round_trip_and_end_cleanly() {
        let msgs = vec![
            ToWorker::Step(StepRequest { actions: StepActions::Given(vec![vec![0.0, 1.0, -1.0]]), observe_each_step: true, rendering: crate::messages::Rendering::RGBD }),
            ToWorker::Shutdown,
        ];
        let mut buf = Vec::new();
        for m in &msgs {
            write_frame(&mut buf, m).unwrap();
        }
        let mut r = &buf[..];
        let a: ToWorker = read_frame(&mut r).unwrap().unwrap();
        let b: ToWorker = read_frame(&mut r).unwrap().unwrap();
        assert_eq!(vec![a, b], msgs);
        assert!(read_frame::<_, ToWorker>(&mut r).unwrap().is_none());
    }

    #[test]
    fn truncated_frame_is_an_error_not_a_clean_end() {
        let mut buf = Vec::new();
        write_frame(&mut buf, &ToWorker::Shutdown).unwrap();
        buf.pop();
        let err = read_frame::<_, ToWorker>(&mut &buf[..]).unwrap_err();
        assert!(format!("{err:#}").contains("inside a frame"));
    }

    #[test]
    fn corrupt_length_is_refused() {
        let buf = u32::MAX.to_le_bytes();
        let err = read_frame::<_, ToWorker>(&mut &buf[..]).unwrap_err();
        assert!(format!("{err}").contains("corrupt"));
    }
}
