use super::*;
use crate::engine::layout::tests::layout;

#[test]
fn call_b_mask_hides_the_pad_and_keeps_the_block_bidirectional() {
    let l = layout();
    let mut new = l.bev_block(1, &[1, 2]);
    new.push(l.vocab.pad, l.future_step(1), 0, TYPE_ACTION);
    let (pos, cap) = (4, 10);
    let mut m = Vec::new();
    push_row_mask(&mut m, pos, &new, true, cap);
    let row = |r: usize| &m[r * cap..(r + 1) * cap];
    // V tokens: all the past, both V's (bidirectional), not the PAD, nothing after.
    for r in 0..2 {
        assert_eq!(row(r), &[true, true, true, true, true, true, false, false, false, false]);
    }
    // The PAD sees everything up to itself.
    assert_eq!(row(2), &[true, true, true, true, true, true, true, false, false, false]);
}

#[test]
fn call_a_mask_hides_queries_from_the_action() {
    let l = layout();
    let mut new = l.action(1, 3);
    l.push_query_block(&mut new, 2);
    let (pos, cap) = (3, 8);
    let mut m = Vec::new();
    push_row_mask(&mut m, pos, &new, false, cap);
    let row = |r: usize| &m[r * cap..(r + 1) * cap];
    assert_eq!(row(0), &[true, true, true, true, false, false, false, false]);
    assert_eq!(row(1), &[true, true, true, true, true, true, false, false]);
    assert_eq!(row(2), &[true, true, true, true, true, true, false, false]);
}

#[test]
fn prefill_chunks_cover_the_prefix_but_its_last_action() {
    let l = layout();
    let p = l.prefix(1, &[0, 1, 2, 3], &[5, 6]);
    let w = l.m + 1;
    assert_eq!(p.len(), l.h * w + 1);
    let mut row = Row::new(0, 0, 0, Sampler::new(SamplingParams::greedy()), None, false);
    row.pending = p.clone();
    let mut seen = Tokens::default();
    for j in 0..l.h {
        row.phase = Phase::Prefill(j);
        let (t, pad) = call_tokens(&l, &row).expect("tokens");
        assert!(!pad && t.len() == w);
        seen.extend(&t);
    }
    assert_eq!(seen, slice_tokens(&p, 0, p.len() - 1));
}
