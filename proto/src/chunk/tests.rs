//! Chunk round trip and one test per rejection, each checking the error's kind.

use super::*;

const RUN: u64 = 0xfeed_beef_0123_4567;
const EXPECT: Expectation = Expectation { run_id_hash: RUN, obs_dim: 5 };

/// A chunk with E = 3, T = 4, D = 5 whose every value is a function of its position.
fn sample_chunk() -> (ChunkLayout, AlignedBuf) {
    let layout = ChunkLayout::new(3, 4, 5).unwrap();
    let mut buf = AlignedBuf::zeroed(layout.total_bytes());
    let meta = ChunkMeta { run_id_hash: RUN, actor_id: 9, policy_version: 12, seq_no: 34 };
    let mut writer = ChunkWriter::new(buf.as_bytes_mut(), layout, &meta).unwrap();
    for t in 0..=4 {
        for (idx, x) in writer.obs_row_mut(t).iter_mut().enumerate() {
            *x = t as f32 * 100.0 + idx as f32;
        }
        for (env_idx, v) in writer.value_row_mut(t).iter_mut().enumerate() {
            *v = -(t as f32) - env_idx as f32 * 0.5;
        }
    }
    for t in 0..4 {
        for env_idx in 0..3 {
            writer.actions_row_mut(t)[env_idx] = ((t * 3 + env_idx) * 7 % 91) as u16;
            writer.logp_row_mut(t)[env_idx] = -0.1 * (t + env_idx) as f32;
            writer.reward_row_mut(t)[env_idx] = 0.25 * t as f32;
            writer.done_row_mut(t)[env_idx] = u8::from(t == 3 && env_idx == 1);
            writer.truncated_row_mut(t)[env_idx] = u8::from(t == 3 && env_idx == 2);
            writer.trunc_value_row_mut(t)[env_idx] = if t == 3 && env_idx == 2 { 1.5 } else { 0.0 };
        }
    }
    assert_eq!(writer.finish().len(), layout.total_bytes());
    (layout, buf)
}

fn kind_of(bytes: &[u8]) -> ChunkErrorKind {
    match ChunkView::parse(bytes, &EXPECT) {
        Ok(_) => panic!("chunk was accepted"),
        Err(e) => e.kind(),
    }
}

/// Sets one element of a column in place.
fn poke<T: bytemuck::Pod>(buf: &mut AlignedBuf, layout: &ChunkLayout, column: Column, idx: usize, value: T) {
    let range = layout.range(column);
    bytemuck::cast_slice_mut::<u8, T>(&mut buf.as_bytes_mut()[range])[idx] = value;
}

#[test]
fn layout_is_64_byte_aligned_and_tight() {
    let layout = ChunkLayout::new(64, 64, 998).unwrap();
    let mut prev_end = HEADER_BYTES;
    for column in Column::ALL {
        let range = layout.range(column);
        assert_eq!(range.start % COLUMN_ALIGN, 0, "{}", column.name());
        assert!(range.start >= prev_end && range.start - prev_end < COLUMN_ALIGN);
        prev_end = range.end;
    }
    assert_eq!(layout.total_bytes(), prev_end);
    // obs dominates: 65·64·998·4 = 16,606,720 bytes of about 16.7 MB.
    assert_eq!(layout.range(Column::Obs).len(), 65 * 64 * 998 * 4);
    assert!(ChunkLayout::new(0, 1, 1).is_err());
    assert!(ChunkLayout::new(MAX_NUM_ENVS + 1, 1, 1).is_err());
    assert_eq!(ChunkLayout::new(MAX_NUM_ENVS, MAX_NUM_STEPS, 8).unwrap_err().kind(), ChunkErrorKind::BadShape);
}

#[test]
fn round_trip() {
    let (layout, buf) = sample_chunk();
    let view = ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap();
    let header = view.header();
    assert_eq!(header.magic, CHUNK_MAGIC);
    assert_eq!(&buf.as_bytes()[..4], b"TPSC");
    assert_eq!(header.layout_version, LAYOUT_VERSION);
    assert_eq!((header.actor_id, header.policy_version, header.seq_no), (9, 12, 34));
    assert_eq!((view.num_envs(), view.num_steps(), view.obs_dim()), (3, 4, 5));
    assert_eq!(*view.layout(), layout);
    assert_eq!(view.obs().len(), 5 * 3 * 5);
    assert_eq!(view.obs_row(4)[7], 407.0);
    assert_eq!(view.obs()[2 * 15 + 14], 214.0);
    assert_eq!(view.values().len(), 5 * 3);
    assert_eq!(view.values()[4 * 3 + 2], -5.0);
    assert_eq!(view.actions()[3 * 3 + 2], 77, "(t·3 + env)·7 mod 91 at t = 3, env = 2");
    assert_eq!(view.logp()[5], -0.1 * 3.0);
    assert_eq!(view.rewards()[9], 0.75);
    assert_eq!(view.dones(), &[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0]);
    assert_eq!(view.truncated(), &[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]);
    assert_eq!(view.trunc_values(), &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5]);
    assert_eq!((view.actor_id(), view.policy_version(), view.seq_no()), (9, 12, 34));
    // The same bytes copied to any alignment and back into an AlignedBuf parse the same.
    let mut shifted = vec![0u8; buf.len() + 1];
    shifted[1..].copy_from_slice(buf.as_bytes());
    let copy = AlignedBuf::from_bytes(&shifted[1..]);
    assert_eq!(ChunkView::parse(copy.as_bytes(), &EXPECT).unwrap().obs(), view.obs());
}

#[test]
fn writer_zeroes_gaps_and_rejects_bad_buffers() {
    let layout = ChunkLayout::new(3, 4, 5).unwrap();
    let mut buf = AlignedBuf::from_bytes(&vec![0xAB; layout.total_bytes()]);
    ChunkWriter::new(buf.as_bytes_mut(), layout, &ChunkMeta::default()).unwrap();
    let bytes = buf.as_bytes();
    assert!(bytes[48..64].iter().all(|&b| b == 0), "reserved header bytes");
    let mut prev_end = HEADER_BYTES;
    for column in Column::ALL {
        let range = layout.range(column);
        assert!(bytes[prev_end..range.start].iter().all(|&b| b == 0), "gap before {}", column.name());
        prev_end = range.end;
    }
    let mut short = AlignedBuf::zeroed(layout.total_bytes() - 1);
    let err = ChunkWriter::new(short.as_bytes_mut(), layout, &ChunkMeta::default()).unwrap_err();
    assert_eq!(err.kind(), ChunkErrorKind::BadLength);
    let mut big = AlignedBuf::zeroed(layout.total_bytes() + 8);
    let err =
        ChunkWriter::new(&mut big.as_bytes_mut()[1..=layout.total_bytes()], layout, &ChunkMeta::default()).unwrap_err();
    assert_eq!(err, ChunkError::Misaligned { addr_mod: 1 });
}

#[test]
fn rejects_bad_magic() {
    let (_, mut buf) = sample_chunk();
    buf.as_bytes_mut()[0] = b'X';
    assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::BadMagic);
}

#[test]
fn rejects_other_version_and_unknown_flags() {
    let (_, mut buf) = sample_chunk();
    buf.as_bytes_mut()[4..6].copy_from_slice(&2u16.to_le_bytes());
    assert_eq!(ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap_err(), ChunkError::BadVersion { found: 2 });
    let (_, mut buf) = sample_chunk();
    buf.as_bytes_mut()[6] = 1;
    assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::BadVersion);
}

#[test]
fn rejects_wrong_run() {
    let (_, buf) = sample_chunk();
    let other = Expectation { run_id_hash: RUN ^ 1, ..EXPECT };
    let err = ChunkView::parse(buf.as_bytes(), &other).unwrap_err();
    assert_eq!(err.kind(), ChunkErrorKind::WrongRun);
}

#[test]
fn rejects_bad_shapes() {
    let (_, buf) = sample_chunk();
    let other = Expectation { obs_dim: 6, ..EXPECT };
    assert_eq!(ChunkView::parse(buf.as_bytes(), &other).unwrap_err().kind(), ChunkErrorKind::BadShape);
    for (offset, value) in [(20, 0u32), (24, 0), (28, 0), (20, u32::MAX), (24, 1 << 20), (28, 70_000)] {
        let (_, mut buf) = sample_chunk();
        buf.as_bytes_mut()[offset..offset + 4].copy_from_slice(&value.to_le_bytes());
        assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::BadShape, "header offset {offset} = {value}");
    }
}

#[test]
fn rejects_wrong_lengths() {
    let (layout, buf) = sample_chunk();
    let bytes = buf.as_bytes();
    // Truncated: by one byte, to a bare header, to less than a header, to nothing.
    for len in [layout.total_bytes() - 1, HEADER_BYTES, HEADER_BYTES - 1, 0] {
        assert_eq!(kind_of(&bytes[..len]), ChunkErrorKind::BadLength, "truncated to {len}");
    }
    // Extra bytes after the last column.
    let mut longer = bytes.to_vec();
    longer.extend_from_slice(&[0; 3]);
    let longer = AlignedBuf::from_bytes(&longer);
    let err = ChunkView::parse(longer.as_bytes(), &EXPECT).unwrap_err();
    assert_eq!(err, ChunkError::BadLength { found: layout.total_bytes() + 3, expected: layout.total_bytes() });
    // A header whose T claims more steps than the bytes hold.
    let (_, mut buf) = sample_chunk();
    buf.as_bytes_mut()[24..28].copy_from_slice(&5u32.to_le_bytes());
    assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::BadLength);
}

#[test]
fn rejects_misaligned_start() {
    let (_, buf) = sample_chunk();
    let mut shifted = AlignedBuf::zeroed(buf.len() + 8);
    shifted.as_bytes_mut()[4..4 + buf.len()].copy_from_slice(buf.as_bytes());
    let err = ChunkView::parse(&shifted.as_bytes()[4..4 + buf.len()], &EXPECT).unwrap_err();
    assert_eq!(err, ChunkError::Misaligned { addr_mod: 4 });
    assert_eq!(err.kind(), ChunkErrorKind::Misaligned);
}

#[test]
fn rejects_nan_in_obs() {
    let (layout, mut buf) = sample_chunk();
    // Step 2, env 1, feature 3 of [T+1][E][D] = [5][3][5].
    poke(&mut buf, &layout, Column::Obs, 2 * 15 + 5 + 3, f32::NAN);
    match ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap_err() {
        ChunkError::NonFinite { column: "obs", t: 2, env_idx: 1, value } => assert!(value.is_nan()),
        other => panic!("unexpected {other:?}"),
    }
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Obs, 4 * 15, f32::INFINITY); // the bootstrap row is checked too
    assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::NonFinite);
}

#[test]
fn rejects_nan_in_reward_logp_and_value() {
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Reward, 3 * 3 + 2, f32::NAN);
    let err = ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap_err();
    assert!(matches!(err, ChunkError::NonFinite { column: "reward", t: 3, env_idx: 2, .. }), "{err:?}");
    for column in [Column::Logp, Column::Value, Column::TruncValue] {
        let (layout, mut buf) = sample_chunk();
        poke(&mut buf, &layout, column, 1, f32::NEG_INFINITY);
        assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::NonFinite, "{}", column.name());
    }
}

#[test]
fn rejects_done_and_truncated_not_0_or_1() {
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Done, 4, 2u8);
    let err = ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap_err();
    assert_eq!(err, ChunkError::BadFlag { column: "done", t: 1, env_idx: 1, value: 2 });
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Truncated, 11, 255u8);
    assert_eq!(kind_of(buf.as_bytes()), ChunkErrorKind::BadFlag);
}

#[test]
fn rejects_action_91() {
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Action, 7, NUM_ACTIONS);
    let err = ChunkView::parse(buf.as_bytes(), &EXPECT).unwrap_err();
    assert_eq!(err, ChunkError::BadAction { t: 2, env_idx: 1, value: 91 });
    let (layout, mut buf) = sample_chunk();
    poke(&mut buf, &layout, Column::Action, 0, NUM_ACTIONS - 1);
    assert!(ChunkView::parse(buf.as_bytes(), &EXPECT).is_ok(), "90 is the last valid bin");
}

#[test]
fn error_kinds_have_distinct_names() {
    let mut names: Vec<_> = ChunkErrorKind::ALL.iter().map(|k| k.as_str()).collect();
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), ChunkErrorKind::ALL.len());
}
