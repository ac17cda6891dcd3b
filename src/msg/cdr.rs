//! CDR (XCDR1, plain) encoding of ROS 2 messages, as used on the wire and in ROS 2 bags.
//!
//! A payload is a 4-byte encapsulation header (`00 01` little endian or `00 00` big endian, then
//! two option bytes) followed by the CDR body, aligned relative to the body start. The body is
//! done by `cdr-encoding`, the crate ros2-client itself uses, so bags and DDS agree byte for byte.

use byteorder::{BigEndian, LittleEndian};
use serde::{de::DeserializeOwned, Serialize};

use crate::error::{Error, Result};

/// Encapsulation id of plain little-endian CDR.
const CDR_LE: [u8; 2] = [0x00, 0x01];
/// Encapsulation id of plain big-endian CDR.
const CDR_BE: [u8; 2] = [0x00, 0x00];

/// Encodes `msg` as a little-endian CDR payload with its encapsulation header.
pub fn encode<M: Serialize>(msg: &M) -> Result<Vec<u8>> {
    let body = cdr_encoding::to_vec::<M, LittleEndian>(msg)
        .map_err(|e| Error::Cdr(format!("encode: {e}")))?;
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&CDR_LE);
    out.extend_from_slice(&[0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Decodes a CDR payload (either byte order) into `M`.
///
/// Fails on a bad encapsulation header, truncated data, invalid values (booleans other than 0/1,
/// non-UTF-8 strings) and on more trailing bytes than alignment padding explains (which means the
/// payload is of another type).
pub fn decode<M: DeserializeOwned>(bytes: &[u8]) -> Result<M> {
    if bytes.len() < 4 {
        return Err(Error::Cdr(format!(
            "payload of {} bytes is shorter than the 4-byte encapsulation header",
            bytes.len()
        )));
    }
    let (head, body) = bytes.split_at(4);
    let (msg, used) = match [head[0], head[1]] {
        CDR_LE => cdr_encoding::from_bytes::<M, LittleEndian>(body),
        CDR_BE => cdr_encoding::from_bytes::<M, BigEndian>(body),
        other => {
            return Err(Error::Cdr(format!(
                "unsupported encapsulation {:02x} {:02x} (only plain CDR is supported)",
                other[0], other[1]
            )))
        }
    }
    .map_err(|e| Error::Cdr(format!("decode {}: {e}", std::any::type_name::<M>())))?;
    let trailing = body.len().saturating_sub(used);
    // Serializers may pad the body to a multiple of 4 bytes.
    if trailing > 3 {
        return Err(Error::Cdr(format!(
            "decode {}: {trailing} trailing bytes after the message",
            std::any::type_name::<M>()
        )));
    }
    Ok(msg)
}
