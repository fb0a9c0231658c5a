//! The grasp protocol (`eca_grasp::wire`): byte layout, round trips, every decoding error,
//! the stream splitter's resynchronisation, and no panic on any input.

use eca_grasp::grasp::Grasp;
use eca_grasp::wire::{
    decode, encode, max_frame_len, FrameSplitter, GraspMessage, WireError, WireGrasp, CRC,
    MAX_FRAME_LEN, MAX_WIRE_GRASPS, VERSION,
};
use proptest::prelude::*;

fn grasp(i: usize) -> WireGrasp {
    let f = i as f32;
    WireGrasp {
        row: 10.0 + f,
        col: 20.0 + f,
        angle: -0.25 + 0.1 * f,
        length: 40.5 + f,
        width: 20.25 + f,
        quality: 0.9 - 0.01 * f,
    }
}

fn message(n: usize) -> GraspMessage {
    let mut m = GraspMessage::new(42, 1_130_007_386, 0);
    for i in 0..n {
        m.grasps.push(grasp(i)).unwrap();
    }
    m
}

fn frame_of(m: &GraspMessage) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    encode(m, &mut buf).unwrap().to_vec()
}

/// A frame around arbitrary message bytes `body` (with a correct CRC).
fn frame_of_body(body: &[u8]) -> Vec<u8> {
    let mut raw = body.to_vec();
    raw.extend_from_slice(&CRC.checksum(body).to_le_bytes());
    let mut out = vec![0u8; raw.len() + raw.len() / 254 + 2];
    let n = cobs::try_encode(&raw, &mut out).unwrap();
    out.truncate(n);
    out.push(0);
    out
}

/// Offsets of the COBS length codes of `frame`.
fn code_bytes(frame: &[u8]) -> Vec<usize> {
    let body = &frame[..frame.len() - 1];
    let mut at = vec![];
    let mut i = 0;
    while i < body.len() {
        at.push(i);
        i += body[i] as usize;
    }
    at
}

#[test]
fn crc_is_crc32_iso_hdlc() {
    assert_eq!(CRC.checksum(b"123456789"), 0xCBF4_3926);
}

#[test]
fn the_byte_layout_is_the_documented_one() {
    let mut m = GraspMessage::new(1, 300, 0);
    m.grasps
        .push(WireGrasp {
            row: 41.0,
            col: 43.0,
            angle: -0.5,
            length: 52.5,
            width: 26.25,
            quality: 0.75,
        })
        .unwrap();
    let frame = frame_of(&m);
    // One delimiter, at the end.
    assert_eq!(frame.iter().filter(|&&b| b == 0).count(), 1);
    assert_eq!(frame.last(), Some(&0));
    let mut raw = vec![0u8; frame.len()];
    let n = cobs::decode(&frame[..frame.len() - 1], &mut raw).unwrap();
    raw.truncate(n);
    let mut want = vec![VERSION, 1, 0xAC, 0x02, 0, 1];
    for v in [41.0f32, 43.0, -0.5, 52.5, 26.25, 0.75] {
        want.extend_from_slice(&v.to_le_bytes());
    }
    let crc = CRC.checksum(&want);
    want.extend_from_slice(&crc.to_le_bytes());
    assert_eq!(raw, want);
    // Short frames: COBS adds one byte, the delimiter another.
    assert_eq!(frame.len(), want.len() + 2);
}

#[test]
fn messages_round_trip_and_fit_the_max_frame_len() {
    for n in 0..=MAX_WIRE_GRASPS {
        let m = message(n);
        let f = frame_of(&m);
        assert!(f.len() <= max_frame_len(n), "{n} grasps: {} bytes", f.len());
        assert_eq!(decode(&f).unwrap(), m);
        // Without the delimiter too.
        assert_eq!(decode(&f[..f.len() - 1]).unwrap(), m);
    }
    // The largest values.
    let mut m = message(MAX_WIRE_GRASPS);
    m.sequence = u32::MAX;
    m.cycles = u64::MAX;
    m.error = u8::MAX;
    let f = frame_of(&m);
    assert!(f.len() <= MAX_FRAME_LEN, "{} > {MAX_FRAME_LEN}", f.len());
    assert_eq!(decode(&f).unwrap(), m);
    // A failed frame: error code, no grasps.
    let m = GraspMessage::new(0, 0, 4);
    assert_eq!(decode(&frame_of(&m)).unwrap(), m);
}

#[test]
fn with_grasps_keeps_the_first_and_converts_exactly() {
    let grasps: Vec<Grasp> = (0..MAX_WIRE_GRASPS + 2).map(|i| grasp(i).into()).collect();
    let m = GraspMessage::with_grasps(3, 9, 0, &grasps);
    assert_eq!(m.version, VERSION);
    assert_eq!(m.grasps.len(), MAX_WIRE_GRASPS);
    for (w, g) in m.grasps.iter().zip(&grasps) {
        assert_eq!(Grasp::from(*w), *g);
    }
}

#[test]
fn a_small_buffer_is_an_error() {
    let m = message(2);
    let need = frame_of(&m).len();
    let mut buf = vec![0u8; need - 1];
    assert!(matches!(
        encode(&m, &mut buf),
        Err(WireError::BufferTooSmall { available, .. }) if available == need - 1
    ));
    let mut buf = vec![0u8; need];
    assert_eq!(encode(&m, &mut buf).unwrap().len(), need);
}

#[test]
fn an_empty_frame_is_too_short() {
    assert_eq!(decode(&[]), Err(WireError::TooShort { len: 0, min: 9 }));
    assert_eq!(decode(&[0]), Err(WireError::TooShort { len: 0, min: 9 }));
    // A well-formed COBS frame of 3 bytes.
    assert_eq!(
        decode(&[4, 1, 2, 3, 0]),
        Err(WireError::TooShort { len: 3, min: 9 })
    );
}

#[test]
fn a_corrupted_byte_is_a_crc_mismatch() {
    let mut f = frame_of(&message(2));
    // A byte inside the first grasp, not a COBS code byte.
    let i = (10..f.len())
        .find(|&i| !code_bytes(&f).contains(&i))
        .unwrap();
    f[i] ^= 0x40;
    assert!(f[i] != 0);
    assert!(
        matches!(decode(&f), Err(WireError::CrcMismatch { .. })),
        "{:?}",
        decode(&f)
    );
    let e = decode(&f).unwrap_err().to_string();
    assert!(e.starts_with("CRC mismatch: frame says "), "{e}");
}

#[test]
fn every_single_byte_change_is_detected() {
    let f = frame_of(&message(3));
    for i in 0..f.len() - 1 {
        for v in 1..=255u8 {
            if v == f[i] {
                continue;
            }
            let mut g = f.clone();
            g[i] = v;
            assert!(decode(&g).is_err(), "byte {i} = {v:#04x} decoded");
        }
    }
}

#[test]
fn a_truncated_or_zero_holding_frame_is_bad_cobs() {
    let f = frame_of(&message(2));
    let body = &f[..f.len() - 1];
    // A cut inside a COBS block runs past the end; a cut at a block boundary is valid COBS
    // and fails the length or the CRC check.
    let mut truncated = 0;
    for cut in 1..body.len() {
        match decode(&body[..cut]) {
            Err(WireError::Cobs { len, needed }) => {
                assert_eq!(len, cut);
                assert!(needed > cut);
                truncated += 1;
            }
            Err(WireError::TooShort { .. } | WireError::CrcMismatch { .. }) => {}
            r => panic!("cut at {cut}: {r:?}"),
        }
    }
    assert!(truncated > body.len() / 2, "{truncated} of {}", body.len());
    let mut g = f.clone();
    g[5] = 0;
    assert_eq!(decode(&g), Err(WireError::ZeroInFrame { at: 5 }));
    // A corrupted code byte.
    let mut g = f.clone();
    g[0] = 0xFE;
    assert!(matches!(decode(&g), Err(WireError::Cobs { .. })));
    assert!(decode(&g)
        .unwrap_err()
        .to_string()
        .starts_with("bad COBS encoding"));
}

#[test]
fn another_version_is_refused() {
    let mut m = message(1);
    m.version = 2;
    let f = frame_of(&m);
    assert_eq!(decode(&f), Err(WireError::UnknownVersion(2)));
    assert_eq!(
        WireError::UnknownVersion(2).to_string(),
        "unknown protocol version 2 (this decoder reads version 1)"
    );
}

#[test]
fn too_many_grasps_are_named() {
    // version, sequence 0, cycles 0, error 0, count 9, then one grasp's bytes (the count
    // is refused before the grasps are read).
    let mut body = vec![VERSION, 0, 0, 0, 9];
    body.extend(std::iter::repeat_n(1u8, 24));
    let f = frame_of_body(&body);
    assert_eq!(
        decode(&f),
        Err(WireError::TooManyGrasps {
            count: 9,
            max: MAX_WIRE_GRASPS
        })
    );
}

#[test]
fn a_malformed_message_is_a_postcard_error_and_extra_bytes_are_named() {
    // Count 1, but no grasp follows.
    let f = frame_of_body(&[VERSION, 0, 0, 0, 1]);
    assert!(
        matches!(decode(&f), Err(WireError::Postcard(_))),
        "{:?}",
        decode(&f)
    );
    // A varint that never ends.
    let f = frame_of_body(&[VERSION, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0, 0, 0]);
    assert!(matches!(decode(&f), Err(WireError::Postcard(_))));
    let f = frame_of_body(&[VERSION, 0, 0, 0, 0, 7]);
    assert_eq!(decode(&f), Err(WireError::TrailingBytes { extra: 1 }));
}

#[test]
fn an_over_long_frame_is_refused() {
    let long = vec![1u8; MAX_FRAME_LEN];
    assert_eq!(
        decode(&long),
        Err(WireError::TooLong {
            len: MAX_FRAME_LEN,
            max: MAX_FRAME_LEN - 1
        })
    );
}

#[test]
fn the_splitter_resynchronises_after_garbage() {
    let a = message(1);
    let b = message(3);
    let mut stream = vec![0, 0, 0x13, 0x37]; // leading delimiters and a partial frame
    stream.push(0);
    stream.extend(frame_of(&a));
    stream.extend([0xAA; 5]); // garbage glued to the next frame
    stream.extend(frame_of(&b));
    stream.extend(frame_of(&b));
    stream.extend([0x55; 3 * MAX_FRAME_LEN]); // over-long
    stream.push(0);
    stream.extend(frame_of(&a));
    stream.extend([7, 7]); // truncated at the end of the stream
    let mut results = Vec::new();
    let mut s = FrameSplitter::<MAX_FRAME_LEN>::new();
    s.feed(&stream, |f| results.push(f.and_then(decode)));
    assert_eq!(results.len(), 6, "{results:?}");
    assert!(results[0].is_err(), "{:?}", results[0]);
    assert_eq!(results[1], Ok(a.clone()));
    assert!(results[2].is_err(), "garbage + frame: {:?}", results[2]);
    assert_eq!(results[3], Ok(b));
    assert_eq!(
        results[4],
        Err(WireError::TooLong {
            len: 3 * MAX_FRAME_LEN,
            max: MAX_FRAME_LEN
        })
    );
    assert_eq!(results[5], Ok(a));
    assert_eq!(s.pending(), 2);
    s.reset();
    assert_eq!(s.pending(), 0);
}

#[test]
fn the_splitter_takes_a_frame_byte_by_byte() {
    let m = message(MAX_WIRE_GRASPS);
    let f = frame_of(&m);
    let mut s: FrameSplitter = FrameSplitter::default();
    for &b in &f[..f.len() - 1] {
        assert!(s.push(b).is_none());
    }
    let got = s.push(0).unwrap().unwrap().to_vec();
    assert_eq!(decode(&got), Ok(m));
    assert!(s.push(0).is_none());
}

proptest! {
    #[test]
    fn decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = decode(&bytes);
        let mut s = FrameSplitter::<64>::new();
        s.feed(&bytes, |f| { let _ = f.and_then(decode); });
    }

    #[test]
    fn arbitrary_messages_round_trip(
        seq in any::<u32>(), cycles in any::<u64>(), error in any::<u8>(),
        vals in proptest::collection::vec(any::<[f32; 6]>(), 0..=MAX_WIRE_GRASPS),
    ) {
        let mut m = GraspMessage::new(seq, cycles, error);
        for v in &vals {
            m.grasps.push(WireGrasp {
                row: v[0], col: v[1], angle: v[2], length: v[3], width: v[4], quality: v[5],
            }).unwrap();
        }
        let f = frame_of(&m);
        let back = decode(&f).unwrap();
        // Bit for bit (NaNs included).
        prop_assert_eq!((back.sequence, back.cycles, back.error), (seq, cycles, error));
        prop_assert_eq!(back.grasps.len(), vals.len());
        for (w, v) in back.grasps.iter().zip(&vals) {
            let got = [w.row, w.col, w.angle, w.length, w.width, w.quality].map(f32::to_bits);
            prop_assert_eq!(got, v.map(f32::to_bits));
        }
    }
}
