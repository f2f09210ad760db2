//! The `cedm serve` wire format, version 1 (docs/protocol.md): a 4-byte header, then a payload,
//! all little-endian. Stream transports put a `u32` length before each message; a UDP datagram
//! is one message. This file only encodes and decodes; what a request does is in serve.rs.

/// The protocol version this server speaks.
pub const VERSION: u8 = 1;
/// `version u8, kind u8, id u16`: the id is the client's (0, or a number it counts up); the
/// reply carries the request's. Over UDP a repeat of the id last answered is a retry.
pub const HEADER: usize = 4;
/// The longest message accepted (header included), far above the largest a policy within the
/// runtime's capacities needs (STEP: 4 + 8 + 4 * 64 bytes) and below a UDP datagram's limit.
pub const MAX_MESSAGE: usize = 16 * 1024;

/// Message kinds: requests below 0x80, replies at or above.
pub mod kind {
    pub const HELLO: u8 = 0x01;
    pub const RESET: u8 = 0x02;
    pub const STEP: u8 = 0x03;
    pub const FEED: u8 = 0x04;
    pub const HELLO_OK: u8 = 0x81;
    pub const RESET_OK: u8 = 0x82;
    pub const ACTION: u8 = 0x83;
    pub const FEED_OK: u8 = 0x84;
    pub const ERROR: u8 = 0xFF;
}

/// Error codes carried by an ERROR reply.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum Code {
    /// Shorter than the header.
    Short = 1,
    /// A version this server does not speak.
    Version = 2,
    /// An unknown message kind (or a reply kind sent as a request).
    Kind = 3,
    /// A payload of the wrong length for its kind and the policy's dims.
    Length = 4,
    /// Longer than `MAX_MESSAGE`; its bytes were skipped.
    TooLong = 5,
    /// STEP or FEED before RESET.
    NoEpisode = 6,
    /// The policy refused the step or the fed action (non-finite input, ...); nothing changed.
    Refused = 7,
    /// The episode is over (max_ep_len, or the histogram target ran out); send RESET.
    EpisodeOver = 8,
    /// RESET with a target the policy cannot take (a return for a histogram policy, ...).
    Conditioning = 9,
    /// The server holds as many clients as it will (UDP table or unix connections).
    Busy = 10,
}

/// A decoded request; payloads stay borrowed bytes until the session knows the dims.
#[derive(Debug, PartialEq)]
pub enum Request<'a> {
    Hello,
    Reset { target: Option<f64> },
    Step { last_reward: f64, obs: &'a [u8] },
    Feed { action: &'a [u8] },
}

/// Decode one message (without its stream length prefix).
pub fn decode(msg: &[u8]) -> Result<Request<'_>, (Code, String)> {
    if msg.len() < HEADER {
        return Err((
            Code::Short,
            format!(
                "a message of {} bytes is shorter than the {HEADER}-byte header",
                msg.len()
            ),
        ));
    }
    if msg.len() > MAX_MESSAGE {
        return Err((
            Code::TooLong,
            format!(
                "a message of {} bytes is over the limit of {MAX_MESSAGE}",
                msg.len()
            ),
        ));
    }
    if msg[0] != VERSION {
        // a stream's u32 length prefix sent over UDP (or framed twice) reads as a version
        let prefix = u32::from_le_bytes([msg[0], msg[1], msg[2], msg[3]]) as usize;
        if prefix == msg.len() - 4 && msg.len() > HEADER {
            return Err((
                Code::Version,
                format!(
                    "this message starts with a length prefix ({prefix}, the bytes after it): \
                     a UDP datagram is one message without a prefix, and a stream frames each \
                     message once; send the message alone"
                ),
            ));
        }
        return Err((
            Code::Version,
            format!(
                "protocol version {} is not spoken here; this server speaks version {VERSION}",
                msg[0]
            ),
        ));
    }
    let p = &msg[HEADER..];
    match msg[1] {
        kind::HELLO if p.is_empty() => Ok(Request::Hello),
        kind::HELLO => Err((
            Code::Length,
            format!("HELLO takes no payload, not {} bytes", p.len()),
        )),
        kind::RESET => match p.len() {
            0 => Ok(Request::Reset { target: None }),
            8 => Ok(Request::Reset {
                target: Some(f64::from_le_bytes(p.try_into().unwrap_or_default())),
            }),
            n => Err((
                Code::Length,
                format!("RESET takes no payload or an f64 target return, not {n} bytes"),
            )),
        },
        kind::STEP if p.len() >= 8 => Ok(Request::Step {
            last_reward: f64::from_le_bytes(p[..8].try_into().unwrap_or_default()),
            obs: &p[8..],
        }),
        kind::STEP => Err((
            Code::Length,
            format!(
                "STEP needs an f64 reward and the observation, got {} bytes",
                p.len()
            ),
        )),
        kind::FEED => Ok(Request::Feed { action: p }),
        k => Err((
            Code::Kind,
            format!(
                "unknown request kind 0x{k:02x}; requests are HELLO 1, RESET 2, STEP 3, FEED 4"
            ),
        )),
    }
}

/// Read `n` little-endian f32s from `bytes` into `out`, or say what length was expected.
pub fn read_f32s(bytes: &[u8], out: &mut [f32], what: &str) -> Result<(), (Code, String)> {
    if bytes.len() != out.len() * 4 {
        return Err((
            Code::Length,
            format!(
                "{what} has {} bytes, the policy needs {} f32 values ({} bytes)",
                bytes.len(),
                out.len(),
                out.len() * 4
            ),
        ));
    }
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
    Ok(())
}

/// The id of a request (bytes 2 and 3 of its header; 0 if it has no header).
pub fn request_id(msg: &[u8]) -> u16 {
    match msg {
        [_, _, a, b, ..] => u16::from_le_bytes([*a, *b]),
        _ => 0,
    }
}

/// Put a request's id into its reply (begun by [`begin`] or [`error`]).
pub fn set_id(out: &mut [u8], id: u16) {
    out[2..HEADER].copy_from_slice(&id.to_le_bytes());
}

/// Start a reply of `kind` in `out` (cleared first), its id 0 until [`set_id`].
pub fn begin(out: &mut Vec<u8>, kind: u8) {
    out.clear();
    out.extend_from_slice(&[VERSION, kind, 0, 0]);
}

pub fn error(out: &mut Vec<u8>, code: Code, text: &str) {
    begin(out, kind::ERROR);
    out.extend_from_slice(&(code as u16).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The limit itself is a message (a HELLO of that size then has a payload it does not
    /// take); one byte more is too long.
    #[test]
    fn the_limit_is_inclusive() {
        let mut m = vec![1, 1, 0, 0];
        m.resize(MAX_MESSAGE, 0);
        assert_eq!(decode(&m).unwrap_err().0, Code::Length);
        m.push(0);
        let (code, text) = decode(&m).unwrap_err();
        assert_eq!(code, Code::TooLong);
        assert!(
            text.contains(&format!("{} bytes", MAX_MESSAGE + 1)),
            "{text}"
        );
    }

    #[test]
    fn decodes_and_refuses() {
        assert_eq!(decode(&[1, 1, 0, 0]), Ok(Request::Hello));
        assert_eq!(decode(&[1, 2, 0, 0]), Ok(Request::Reset { target: None }));
        let mut m = vec![1, 2, 0, 0];
        m.extend_from_slice(&3600.0f64.to_le_bytes());
        assert_eq!(
            decode(&m),
            Ok(Request::Reset {
                target: Some(3600.0)
            })
        );
        assert_eq!(decode(&[1, 1]).unwrap_err().0, Code::Short);
        assert_eq!(decode(&[2, 1, 0, 0]).unwrap_err().0, Code::Version);
        assert_eq!(decode(&[1, 0x81, 0, 0]).unwrap_err().0, Code::Kind);
        assert_eq!(decode(&[1, 3, 0, 0, 1]).unwrap_err().0, Code::Length);
        assert_eq!(decode(&[1, 2, 0, 0, 1]).unwrap_err().0, Code::Length);
        // HELLO takes nothing; a length prefix is named as one, not read as a version
        assert_eq!(decode(&[1, 1, 0, 0, 9]).unwrap_err().0, Code::Length);
        let (code, text) = decode(&[4, 0, 0, 0, 1, 1, 0, 0]).unwrap_err();
        assert_eq!(code, Code::Version);
        assert!(text.contains("starts with a length prefix (4"), "{text}");
        assert!(decode(&[4, 1, 0, 0]).unwrap_err().1.contains("version 4"));
        assert_eq!(request_id(&[1, 1, 0x34, 0x12]), 0x1234);
        assert_eq!(request_id(&[1]), 0);
        let mut f = [0.0f32; 2];
        assert_eq!(read_f32s(&[0; 7], &mut f, "x").unwrap_err().0, Code::Length);
        read_f32s(&[0, 0, 128, 63, 0, 0, 0, 64], &mut f, "x").unwrap();
        assert_eq!(f, [1.0, 2.0]);
    }
}
