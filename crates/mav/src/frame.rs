//! MAVLink v1/v2 frame layout: length from the header, CRC check, decoding, encoding.
//!
//! Frame layouts (<https://mavlink.io/en/guide/serialization.html>):
//!
//! ```text
//! v1: 0xFE len seq sysid compid msgid                payload[len] crc_lo crc_hi
//! v2: 0xFD len incompat compat seq sysid compid msgid[3] payload[len] crc_lo crc_hi [signature 13]
//! ```
//!
//! The CRC (X.25 / MCRF4XX) covers every byte after the start marker up to the payload's end, then
//! the message's CRC_EXTRA byte. A message id that the `common` dialect does not define has no
//! known CRC_EXTRA, so its CRC cannot be checked: such frames are reported as
//! [`FrameError::UnknownMessage`] with their length so a caller can skip them.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

/// MAVLink 1 start marker.
pub const STX_V1: u8 = 0xFE;
/// MAVLink 2 start marker.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 2 incompatibility flag: the frame carries a 13-byte signature.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Bytes of a v1 frame that are not payload (marker, 5 header bytes, 2 CRC bytes).
pub const V1_OVERHEAD: usize = 8;
/// Bytes of an unsigned v2 frame that are not payload (marker, 9 header bytes, 2 CRC bytes).
pub const V2_OVERHEAD: usize = 12;
/// Length of a MAVLink 2 signature.
pub const V2_SIGNATURE_LEN: usize = 13;
/// Longest possible frame (signed v2 with a 255-byte payload).
pub const MAX_FRAME_LEN: usize = V2_OVERHEAD + 255 + V2_SIGNATURE_LEN;

/// Why bytes do not form a usable frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// Fewer bytes than the header announces.
    #[error("incomplete frame: {available} bytes available, {needed} needed")]
    Incomplete {
        /// Bytes available.
        available: usize,
        /// Bytes the header says the frame has (or the header length if it is itself cut).
        needed: usize,
    },
    /// The first byte is neither 0xFE nor 0xFD.
    #[error("no MAVLink start marker (byte 0x{byte:02X})")]
    BadMagic {
        /// The byte found.
        byte: u8,
    },
    /// A v2 incompatibility flag this reader does not understand (the frame length is unknown).
    #[error("unsupported MAVLink 2 incompatibility flags 0x{flags:02X}")]
    UnsupportedFlags {
        /// The flags byte.
        flags: u8,
    },
    /// The message id is not in the `common` dialect; its CRC cannot be checked.
    #[error("message id {message_id} is not in the common dialect ({len} byte frame)")]
    UnknownMessage {
        /// Message id.
        message_id: u32,
        /// Frame length from the header.
        len: usize,
    },
    /// The CRC does not match.
    #[error(
        "bad CRC for message id {message_id}: frame has 0x{found:04X}, computed 0x{computed:04X}"
    )]
    BadCrc {
        /// Message id from the header.
        message_id: u32,
        /// CRC carried by the frame.
        found: u16,
        /// CRC computed over the frame.
        computed: u16,
        /// Frame length from the header.
        len: usize,
    },
    /// CRC matched but the payload does not decode (e.g. an enum value out of range).
    #[error("message id {message_id} does not decode: {reason}")]
    Decode {
        /// Message id.
        message_id: u32,
        /// The decoder's message.
        reason: String,
        /// Frame length.
        len: usize,
    },
}

impl FrameError {
    /// Frame length announced by the header, when it is known.
    pub fn frame_len(&self) -> Option<usize> {
        match self {
            FrameError::UnknownMessage { len, .. }
            | FrameError::BadCrc { len, .. }
            | FrameError::Decode { len, .. } => Some(*len),
            _ => None,
        }
    }
}

/// A frame whose CRC matched and whose payload decoded.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    /// Protocol version of the frame.
    pub version: MavlinkVersion,
    /// Sender system/component and sequence number.
    pub header: MavHeader,
    /// The decoded message.
    pub message: MavMessage,
    /// Length of the whole frame in bytes.
    pub len: usize,
    /// Whether the frame carried a MAVLink 2 signature (not verified).
    pub signed: bool,
}

/// Total length of the frame starting at `bytes[0]`, from its header alone.
pub fn frame_len(bytes: &[u8]) -> Result<usize, FrameError> {
    let Some(&stx) = bytes.first() else {
        return Err(FrameError::Incomplete {
            available: 0,
            needed: 2,
        });
    };
    match stx {
        STX_V1 => match bytes.get(1) {
            Some(&len) => Ok(V1_OVERHEAD + usize::from(len)),
            None => Err(FrameError::Incomplete {
                available: bytes.len(),
                needed: 2,
            }),
        },
        STX_V2 => {
            let (Some(&len), Some(&flags)) = (bytes.get(1), bytes.get(2)) else {
                return Err(FrameError::Incomplete {
                    available: bytes.len(),
                    needed: 3,
                });
            };
            if flags & !IFLAG_SIGNED != 0 {
                return Err(FrameError::UnsupportedFlags { flags });
            }
            let signature = if flags & IFLAG_SIGNED != 0 {
                V2_SIGNATURE_LEN
            } else {
                0
            };
            Ok(V2_OVERHEAD + usize::from(len) + signature)
        }
        byte => Err(FrameError::BadMagic { byte }),
    }
}

/// Is `id` a message of the `common` dialect?
pub fn is_known_message(id: u32) -> bool {
    // `default_message_from_id` is generated from the same table as `extra_crc` and `parse`.
    MavMessage::default_message_from_id(id).is_some()
}

/// Check and decode the frame at the start of `bytes` (extra bytes after it are ignored).
pub fn decode_frame(bytes: &[u8]) -> Result<DecodedFrame, FrameError> {
    let len = frame_len(bytes)?;
    let Some(frame) = bytes.get(..len) else {
        return Err(FrameError::Incomplete {
            available: bytes.len(),
            needed: len,
        });
    };
    let (version, header_len, sequence, system_id, component_id, message_id, signed) =
        match frame[0] {
            STX_V1 => (
                MavlinkVersion::V1,
                6usize,
                frame[2],
                frame[3],
                frame[4],
                u32::from(frame[5]),
                false,
            ),
            _ => (
                MavlinkVersion::V2,
                10usize,
                frame[4],
                frame[5],
                frame[6],
                u32::from_le_bytes([frame[7], frame[8], frame[9], 0]),
                frame[2] & IFLAG_SIGNED != 0,
            ),
        };
    let payload_len = usize::from(frame[1]);
    let crc_at = header_len + payload_len;
    if !is_known_message(message_id) {
        return Err(FrameError::UnknownMessage { message_id, len });
    }
    let found = u16::from_le_bytes([frame[crc_at], frame[crc_at + 1]]);
    let computed = mavlink::calculate_crc(&frame[1..crc_at], MavMessage::extra_crc(message_id));
    if found != computed {
        return Err(FrameError::BadCrc {
            message_id,
            found,
            computed,
            len,
        });
    }
    let payload = &frame[header_len..crc_at];
    let message =
        MavMessage::parse(version, message_id, payload).map_err(|e| FrameError::Decode {
            message_id,
            reason: e.to_string(),
            len,
        })?;
    Ok(DecodedFrame {
        version,
        header: MavHeader {
            system_id: system_id.into(),
            component_id,
            sequence,
        },
        message,
        len,
        signed,
    })
}

/// Serialise `message` as one frame (unsigned) and append it to `out`; returns the frame length.
pub fn encode_frame(
    version: MavlinkVersion,
    header: MavHeader,
    message: &MavMessage,
    out: &mut Vec<u8>,
) -> Result<usize, FrameEncodeError> {
    let before = out.len();
    mavlink::write_versioned_msg(out, version, header, message).map_err(|e| FrameEncodeError {
        message: message.message_name(),
        reason: e.to_string(),
    })?;
    Ok(out.len() - before)
}

/// A message could not be serialised (e.g. a v2-only message id with MAVLink 1).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("cannot encode {message}: {reason}")]
pub struct FrameEncodeError {
    /// Message name.
    pub message: &'static str,
    /// Encoder's message.
    pub reason: String,
}
