use super::*;

const L: LayoutHash = LayoutHash(0x0bad_cafe_f00d_0001);

fn meta() -> ChunkMeta {
    ChunkMeta { layout_hash: L, policy_version: 7, reward_net_version: 3, actor_id: 2, env_index: 1, sequence: 42 }
}

fn expect() -> ChunkExpect {
    ChunkExpect::new(L, 11, 5)
}

fn encoded(t: usize) -> Vec<u8> {
    RolloutChunk::synthetic(meta(), t, 11, 5, 1).encode().unwrap()
}

fn err(bytes: &[u8], e: &ChunkExpect) -> ChunkError {
    RolloutChunk::decode(bytes, e).unwrap_err()
}

#[test]
fn header_struct_matches_wire_offsets() {
    let bytes = encoded(8);
    let h = ChunkHeader::read(&bytes).unwrap();
    // The repr(C) struct's memory is the wire header on a little-endian machine.
    #[cfg(target_endian = "little")]
    {
        let raw: [u8; CHUNK_HEADER_LEN] = unsafe { std::mem::transmute(h) };
        assert_eq!(&raw[..], &bytes[..CHUNK_HEADER_LEN]);
    }
    assert_eq!(h.t_steps, 8);
    assert_eq!(h.meta(), meta());
}

#[test]
fn round_trip_is_exact_and_reencodes_byte_identical() {
    for t in [1, 3, 2048] {
        let c = RolloutChunk::synthetic(meta(), t, 11, 5, t as u64);
        let bytes = c.encode().unwrap();
        assert_eq!(bytes.len(), encoded_len(t, 11, 5));
        assert_eq!(bytes.len() % 8, 0);
        let d = RolloutChunk::decode(&bytes, &expect()).unwrap();
        assert_eq!(d, c);
        assert_eq!(d.encode().unwrap(), bytes);
    }
    // The thesis's sizes: 2048 steps of obs 11, act 5 are about 252 KiB.
    assert_eq!(encoded_len(2048, 11, 5), 64 + 2048 * (4 * 31 + 2));
}

#[test]
fn each_bad_input_has_its_own_error() {
    let good = encoded(16);
    let e = expect();
    assert!(matches!(err(&good[..10], &e), ChunkError::Truncated { what: "header", .. }));
    assert!(matches!(err(&good[..good.len() - 8], &e), ChunkError::Truncated { what: "body", .. }));
    let mut longer = good.clone();
    longer.extend_from_slice(&[0; 8]);
    assert!(matches!(err(&longer, &e), ChunkError::TrailingBytes { .. }));
    assert!(matches!(err(&good, &ChunkExpect { max_bytes: 1000, ..e }), ChunkError::Oversized { .. }));

    let mut m = good.clone();
    m[0..4].copy_from_slice(b"GIF8");
    assert!(matches!(err(&m, &e), ChunkError::BadMagic { .. }));
    let mut m = good.clone();
    m[4] = 2;
    assert_eq!(err(&m, &e), ChunkError::UnsupportedProtocol { found: 2, expected: 1 });
    let other = ChunkExpect { layout_hash: LayoutHash(5), ..e };
    assert!(matches!(err(&good, &other), ChunkError::LayoutMismatch { .. }));
    let other = ChunkExpect { obs_dim: 12, ..e };
    assert!(matches!(err(&good, &other), ChunkError::ShapeMismatch { field: "obs_dim", .. }));

    // A header declaring a huge shape is refused before anything is allocated or read.
    let mut m = good.clone();
    m[48..52].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(err(&m, &e), ChunkError::Oversized { .. }));

    let mut m = good.clone();
    m[100] ^= 0x40;
    assert!(matches!(err(&m, &e), ChunkError::Checksum { .. }));

    let offsets = column_offsets(16, 11, 5);
    let (_, rewards_at, _) = offsets.iter().find(|c| c.0 == "rewards").copied().unwrap();
    for (value, name) in [(f32::NAN, "nan"), (f32::INFINITY, "inf"), (f32::NEG_INFINITY, "-inf")] {
        let mut m = good.clone();
        m[rewards_at + 4 * 3..rewards_at + 4 * 4].copy_from_slice(&value.to_le_bytes());
        reseal(&mut m);
        match err(&m, &e) {
            ChunkError::NonFinite { field: "rewards", index: 3, .. } => {}
            other => panic!("{name}: {other:?}"),
        }
    }
    let (_, flags_at, _) = offsets.iter().find(|c| c.0 == "flags").copied().unwrap();
    let mut m = good.clone();
    m[flags_at + 2] = 0x80;
    reseal(&mut m);
    assert!(matches!(err(&m, &e), ChunkError::BadFlags { index: 2, .. }));

    // Every variant's message names what it is about.
    assert!(err(&good[..10], &e).to_string().contains("truncated"));
    assert!(err(&good, &other).to_string().contains("obs_dim"));
}

#[test]
fn encoder_refuses_what_the_decoder_would() {
    let mut c = RolloutChunk::synthetic(meta(), 4, 11, 5, 0);
    c.obs[7] = f32::NAN;
    assert!(matches!(c.encode(), Err(ChunkError::NonFinite { field: "obs", index: 7, .. })));
    let mut c = RolloutChunk::synthetic(meta(), 4, 11, 5, 0);
    c.actions.pop();
    assert!(matches!(c.encode(), Err(ChunkError::ColumnLength { field: "actions", .. })));
    let c = RolloutChunk::zeros(meta(), 0, 11, 5);
    assert_eq!(c.encode(), Err(ChunkError::Empty));
}

#[test]
#[ignore = "timing, run by hand: cargo test --release -p pnp-proto -- --ignored --nocapture"]
fn encode_decode_speed() {
    let c = RolloutChunk::synthetic(meta(), 2048, 11, 5, 1);
    let mut buf = c.encode().unwrap();
    let n = 2000;
    let t = std::time::Instant::now();
    for _ in 0..n {
        c.encode_into(&mut buf).unwrap();
    }
    let enc = t.elapsed().as_secs_f64() / n as f64;
    let mut d = RolloutChunk::default();
    let t = std::time::Instant::now();
    for _ in 0..n {
        d.decode_from(&buf, &expect()).unwrap();
    }
    let dec = t.elapsed().as_secs_f64() / n as f64;
    let t = std::time::Instant::now();
    let mut x = 0;
    for _ in 0..n {
        x ^= crc32c::crc32c(&buf);
    }
    let crc = t.elapsed().as_secs_f64() / n as f64;
    let gb = buf.len() as f64 / 1e9;
    println!("encode {:.1} us ({:.1} GB/s), decode {:.1} us ({:.1} GB/s), crc32c {:.1} us ({:.1} GB/s) {x}", enc * 1e6, gb / enc, dec * 1e6, gb / dec, crc * 1e6, gb / crc);
}
