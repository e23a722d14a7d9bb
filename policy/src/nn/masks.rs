//! big_vision attention mask and RoPE positions, built once per chunk on the host.
//!
//! Rule (`make_attn_mask`): with `c = cumsum(ar)`, query `i` may attend key `j` iff
//! `c[j] <= c[i]` and both tokens are valid. Positions are `cumsum(valid) - 1` over the whole
//! sequence (prefix then suffix). Both are computed over the full sequence and then sliced, so
//! the prefix pass, the cached denoising steps and the joint loss pass all see one rule.

use crate::nn::layers::BIG_NEG;
use candle_core::{Device, Result, Tensor};
use std::ops::Range;

/// `cumsum(valid) - 1` per example.
pub fn positions(valid: &[Vec<bool>]) -> Vec<Vec<i64>> {
    valid
        .iter()
        .map(|row| {
            let mut c = 0i64;
            row.iter().map(|&v| {
                c += v as i64;
                c - 1
            }).collect()
        })
        .collect()
}

/// Boolean mask `[B][Lq][Lk]` for queries `q` (a range of the sequence) against keys
/// `0..q.end`. `valid`: `[B][L]`, `ar`: `[L]` with `L >= q.end`.
pub fn attn_mask(valid: &[Vec<bool>], ar: &[bool], q: Range<usize>) -> Vec<Vec<Vec<bool>>> {
    let lk = q.end;
    let mut cum = Vec::with_capacity(lk);
    let mut c = 0i32;
    for &a in &ar[..lk] {
        c += a as i32;
        cum.push(c);
    }
    valid
        .iter()
        .map(|row| {
            q.clone()
                .map(|i| (0..lk).map(|j| row[i] && row[j] && cum[j] <= cum[i]).collect())
                .collect()
        })
        .collect()
}

/// Additive attention bias `[B, 1, Lq, 1, Lk]`: 0 where allowed, openpi's -2.38e38 elsewhere;
/// `None` when everything is allowed (then attention skips the add).
pub fn attn_bias(valid: &[Vec<bool>], ar: &[bool], q: Range<usize>, dev: &Device) -> Result<Option<Tensor>> {
    let (b, lq, lk) = (valid.len(), q.len(), q.end);
    let mask = attn_mask(valid, ar, q);
    if mask.iter().flatten().flatten().all(|&m| m) {
        return Ok(None);
    }
    let data: Vec<f32> = mask.iter().flatten().flatten().map(|&m| if m { 0.0 } else { BIG_NEG }).collect();
    Tensor::from_vec(data, (b, 1, lq, 1, lk), dev).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pi0_suffix_rule_state_sees_prefix_actions_see_all() {
        // prefix of 2 (second invalid) | state | 2 actions
        let valid = vec![vec![true, false, true, true, true]];
        let ar = vec![false, false, true, true, false];
        let m = &attn_mask(&valid, &ar, 0..5)[0];
        assert_eq!(m[0], vec![true, false, false, false, false]); // prefix sees valid prefix only
        assert_eq!(m[2], vec![true, false, true, false, false]); // state: prefix + itself
        assert_eq!(m[3], vec![true, false, true, true, true]); // actions: everything valid
        assert_eq!(m[1], vec![false; 5]); // invalid query attends nothing
        let sub = &attn_mask(&valid, &ar, 2..5)[0];
        assert_eq!(sub, &m[2..].to_vec());
    }

    #[test]
    fn masked_tokens_shift_later_positions() {
        assert_eq!(positions(&[vec![true, false, true, true]]), vec![vec![0, 0, 1, 2]]);
    }
}
