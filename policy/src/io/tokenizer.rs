//! PaliGemma prompt tokenizer: a reader for SentencePiece `.model` files that encodes as
//! SentencePiece's BPE does (what Gemma/PaliGemma ship), offline, plus openpi's prompt cleaning
//! and padding.
//!
//! SentencePiece's semantics, as its `normalizer.cc` and `bpe_model.cc` define them:
//! * normalise: drop leading spaces, collapse runs and drop trailing ones when
//!   `remove_extra_whitespaces`; prepend a space when `add_dummy_prefix` (non-empty input);
//!   spaces become `▁` when `escape_whitespaces`. Only the identity normaliser (no precompiled
//!   character map, as Gemma's) is supported; others are refused rather than tokenized wrongly;
//! * split into symbols: at each position the longest user-defined piece (frozen: never merged),
//!   else one character;
//! * merge: repeatedly the adjacent unfrozen pair whose concatenation is a piece (normal,
//!   user-defined or unused) with the highest score, leftmost on ties;
//! * emit: a piece's id; an unused piece is split back into the pieces it was merged from; an
//!   unknown symbol becomes its UTF-8 byte pieces with byte fallback, else `<unk>` (one per
//!   run of unknown symbols).
//!
//! Digit splitting and whitespace splitting are training-time rules: they shape the vocabulary,
//! and encoding needs nothing more. Unigram models are refused.

use anyhow::{anyhow, bail, ensure, Result};
use std::collections::HashMap;
use std::path::Path;

/// File names looked for in a checkpoint directory, in order.
pub const TOKENIZER_FILES: &[&str] = &["tokenizer.model", "paligemma_tokenizer.model"];

const NORMAL: i32 = 1;
const UNKNOWN: i32 = 2;
const CONTROL: i32 = 3;
const USER_DEFINED: i32 = 4;
const UNUSED: i32 = 5;
const BYTE: i32 = 6;

const SPACE: char = '\u{2581}';

#[derive(Debug, Clone)]
pub struct Tokenizer {
    /// Pieces BPE may form and emit (normal, user-defined, unused): text -> (id, score, kind).
    pieces: HashMap<String, (u32, f32, i32)>,
    /// User-defined pieces by first character, longest first.
    user_defined: HashMap<char, Vec<String>>,
    byte_ids: [Option<u32>; 256],
    byte_fallback: bool,
    unk_id: u32,
    bos_id: u32,
    add_dummy_prefix: bool,
    remove_extra_whitespaces: bool,
    escape_whitespaces: bool,
    /// Number of pieces: every id the tokenizer can emit is below this.
    vocab_size: usize,
}

/// A mergeable adjacent pair in [`Tokenizer::encode`]'s queue: the highest score first, the
/// leftmost on ties (SentencePiece's order), `len` the merged piece's length in bytes when
/// queued.
struct Candidate {
    score: f32,
    left: usize,
    right: usize,
    len: usize,
}

impl PartialEq for Candidate {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == std::cmp::Ordering::Equal
    }
}

impl Eq for Candidate {}

impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Candidate {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.score.total_cmp(&other.score).then_with(|| other.left.cmp(&self.left))
    }
}

/// openpi's cleaning: strip, `_` → space, newline → space.
pub fn clean_prompt(prompt: &str) -> String {
    prompt.trim().replace(['_', '\n'], " ")
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn varint(&mut self) -> Result<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or_else(|| anyhow!("truncated varint"))?;
            self.pos += 1;
            v |= ((b & 0x7f) as u64) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        bail!("varint too long")
    }

    /// Next `(field, wire_type, payload)`; payload is the bytes of a length-delimited field,
    /// or the little-endian value bytes otherwise.
    fn field(&mut self) -> Result<Option<(u64, u64, &'a [u8], u64)>> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let (field, wire) = (key >> 3, key & 7);
        let start = self.pos;
        let (bytes, val) = match wire {
            0 => {
                let v = self.varint()?;
                (&self.buf[start..self.pos], v)
            }
            1 => (self.take(8)?, 0),
            2 => {
                let n = self.varint()? as usize;
                (self.take(n)?, 0)
            }
            5 => (self.take(4)?, 0),
            _ => bail!("unsupported protobuf wire type {wire}"),
        };
        Ok(Some((field, wire, bytes, val)))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self.buf.get(self.pos..self.pos + n).ok_or_else(|| anyhow!("truncated field"))?;
        self.pos += n;
        Ok(s)
    }
}

impl Tokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| anyhow!("reading tokenizer {}: {e}", path.display()))?;
        Self::from_bytes(&bytes).map_err(|e| anyhow!("tokenizer {}: {e}", path.display()))
    }

    /// The first tokenizer file found in a checkpoint directory, if any.
    pub fn find_in(dir: &Path) -> Result<Option<Self>> {
        for name in TOKENIZER_FILES {
            let p = dir.join(name);
            if p.exists() {
                return Self::from_file(&p).map(Some);
            }
        }
        Ok(None)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let mut pieces = Vec::new();
        let (mut model_type, mut unk_id, mut bos_id) = (1u64, 0u64, 1u64);
        let (mut byte_fallback, mut treat_whitespace_as_suffix) = (false, false);
        // NormalizerSpec defaults (sentencepiece_model.proto).
        let (mut add_dummy_prefix, mut remove_extra_whitespaces, mut escape_whitespaces) = (true, true, true);
        let (mut normalizer, mut charsmap_len) = (String::new(), 0usize);
        let mut r = Reader { buf: bytes, pos: 0 };
        while let Some((field, _, payload, _)) = r.field()? {
            let mut sub = Reader { buf: payload, pos: 0 };
            match field {
                1 => {
                    let (mut text, mut score, mut kind) = (String::new(), 0f32, NORMAL);
                    while let Some((f, _, b, v)) = sub.field()? {
                        match f {
                            1 => text = String::from_utf8(b.to_vec())?,
                            2 => score = f32::from_le_bytes(b.try_into()?),
                            3 => kind = v as i32,
                            _ => {}
                        }
                    }
                    pieces.push((text, score, kind));
                }
                2 => {
                    while let Some((f, _, _, v)) = sub.field()? {
                        match f {
                            3 => model_type = v,
                            24 => treat_whitespace_as_suffix = v != 0,
                            35 => byte_fallback = v != 0,
                            40 => unk_id = v,
                            41 => bos_id = v,
                            _ => {}
                        }
                    }
                }
                3 => {
                    while let Some((f, _, b, v)) = sub.field()? {
                        match f {
                            1 => normalizer = String::from_utf8_lossy(b).into_owned(),
                            2 => charsmap_len = b.len(),
                            3 => add_dummy_prefix = v != 0,
                            4 => remove_extra_whitespaces = v != 0,
                            5 => escape_whitespaces = v != 0,
                            _ => {}
                        }
                    }
                }
                _ => {}
            }
        }
        ensure!(!pieces.is_empty(), "no pieces (not a SentencePiece model?)");
        ensure!(model_type == 2, "only SentencePiece BPE models are supported (model_type {model_type})");
        ensure!(
            charsmap_len == 0,
            "its normaliser {normalizer:?} maps characters (a precompiled charsmap); only the identity normaliser (Gemma's and PaliGemma's) is supported"
        );
        ensure!(!treat_whitespace_as_suffix, "treat_whitespace_as_suffix models are not supported");
        let vocab_size = pieces.len();
        let mut map = HashMap::new();
        let mut user_defined: HashMap<char, Vec<String>> = HashMap::new();
        let mut byte_ids = [None; 256];
        for (i, (text, score, kind)) in pieces.into_iter().enumerate() {
            let id = i as u32;
            match kind {
                BYTE => {
                    if let Some(hex) = text.strip_prefix("<0x").and_then(|t| t.strip_suffix('>')) {
                        byte_ids[u8::from_str_radix(hex, 16)? as usize] = Some(id);
                    }
                }
                NORMAL | USER_DEFINED | UNUSED => {
                    if kind == USER_DEFINED {
                        if let Some(c) = text.chars().next() {
                            user_defined.entry(c).or_default().push(text.clone());
                        }
                    }
                    map.entry(text).or_insert((id, score, kind));
                }
                _ => {}
            }
        }
        for list in user_defined.values_mut() {
            list.sort_by_key(|p| std::cmp::Reverse(p.len()));
        }
        // Files written by earlier versions of our fixture writer carry byte pieces without
        // the flag; SentencePiece only has byte pieces with byte fallback on.
        byte_fallback |= byte_ids.iter().any(Option::is_some);
        Ok(Self {
            pieces: map,
            user_defined,
            byte_ids,
            byte_fallback,
            unk_id: unk_id as u32,
            bos_id: bos_id as u32,
            add_dummy_prefix,
            remove_extra_whitespaces,
            escape_whitespaces,
            vocab_size,
        })
    }

    pub fn vocab_size(&self) -> usize {
        self.vocab_size
    }

    pub fn bos_id(&self) -> u32 {
        self.bos_id
    }

    /// SentencePiece's normaliser with the identity rule (see the module docs).
    fn normalize(&self, text: &str) -> String {
        let mut chars: Vec<char> = text.chars().collect();
        if self.remove_extra_whitespaces {
            let start = chars.iter().position(|&c| c != ' ').unwrap_or(chars.len());
            chars.drain(..start);
        }
        if chars.is_empty() {
            return String::new();
        }
        let space = if self.escape_whitespaces { SPACE } else { ' ' };
        let mut out = String::with_capacity(text.len() + 3);
        if self.add_dummy_prefix {
            out.push(space);
        }
        let mut prev_space = self.remove_extra_whitespaces;
        for c in chars {
            if c == ' ' {
                if !prev_space {
                    out.push(space);
                }
                prev_space = self.remove_extra_whitespaces;
            } else {
                out.push(c);
                prev_space = false;
            }
        }
        if self.remove_extra_whitespaces {
            while out.ends_with(space) {
                out.pop();
            }
        }
        out
    }

    /// Symbols of a normalised text: the longest user-defined piece at each position (frozen),
    /// else one character.
    fn symbols(&self, norm: &str) -> Vec<(String, bool)> {
        let mut out = Vec::new();
        let mut rest = norm;
        while let Some(c) = rest.chars().next() {
            let user = self.user_defined.get(&c).and_then(|list| list.iter().find(|p| rest.starts_with(p.as_str())));
            let len = user.map_or(c.len_utf8(), |p| p.len());
            out.push((rest[..len].to_string(), user.is_some()));
            rest = &rest[len..];
        }
        out
    }

    /// Token ids of `text` exactly as SentencePiece's `encode(text)` gives them (no BOS/EOS).
    ///
    /// SentencePiece's own algorithm (`bpe_model.cc`): the symbols form a linked list and every
    /// mergeable adjacent pair waits in a priority queue by (score, leftmost); a popped pair
    /// whose sides have changed since it was queued is skipped. Each merge queues at most two
    /// new pairs, so a text of n characters costs O(n log n), where rescanning every pair per
    /// merge cost O(n^2) (a 50,000-character prompt took 31 s that way).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let norm = self.normalize(text);
        let mut syms = self.symbols(&norm);
        let n = syms.len();
        // Neighbours in the list; `usize::MAX` marks an end. A merged-away symbol is emptied.
        let mut prev: Vec<usize> = (0..n).map(|i| i.wrapping_sub(1)).collect();
        let mut next: Vec<usize> = (1..=n).map(|i| if i == n { usize::MAX } else { i }).collect();
        let mut queue = std::collections::BinaryHeap::new();
        let push = |queue: &mut std::collections::BinaryHeap<Candidate>, syms: &[(String, bool)], left: usize, right: usize| {
            if right == usize::MAX || syms[left].1 || syms[right].1 {
                return;
            }
            let cat = format!("{}{}", syms[left].0, syms[right].0);
            if let Some(&(_, score, _)) = self.pieces.get(&cat) {
                queue.push(Candidate { score, left, right, len: cat.len() });
            }
        };
        for i in 0..n.saturating_sub(1) {
            push(&mut queue, &syms, i, i + 1);
        }
        // Unused pieces formed by a merge, and the two symbols they were made from.
        let mut rev_merge: HashMap<String, (String, String)> = HashMap::new();
        while let Some(Candidate { left, right, len, .. }) = queue.pop() {
            // Stale: a side was merged into something else since (symbols only grow).
            if syms[left].0.is_empty() || syms[right].0.is_empty() || syms[left].0.len() + syms[right].0.len() != len {
                continue;
            }
            let r = std::mem::take(&mut syms[right].0);
            let l = std::mem::take(&mut syms[left].0);
            let merged = format!("{l}{r}");
            if self.pieces.get(&merged).is_some_and(|p| p.2 == UNUSED) {
                rev_merge.insert(merged.clone(), (l, r));
            }
            syms[left].0 = merged;
            next[left] = next[right];
            if next[right] != usize::MAX {
                prev[next[right]] = left;
            }
            if prev[left] != usize::MAX {
                push(&mut queue, &syms, prev[left], left);
            }
            push(&mut queue, &syms, left, next[left]);
        }
        let mut out = Vec::with_capacity(n);
        for (s, _) in syms.iter().filter(|(s, _)| !s.is_empty()) {
            self.emit(s, &rev_merge, &mut out);
        }
        out
    }

    fn emit(&self, piece: &str, rev_merge: &HashMap<String, (String, String)>, out: &mut Vec<u32>) {
        match self.pieces.get(piece) {
            Some(&(_, _, UNUSED)) if rev_merge.contains_key(piece) => {
                let (l, r) = &rev_merge[piece];
                self.emit(l, rev_merge, out);
                self.emit(r, rev_merge, out);
            }
            Some(&(id, _, _)) => out.push(id),
            None if self.byte_fallback => out.extend(piece.bytes().map(|b| self.byte_ids[b as usize].unwrap_or(self.unk_id))),
            // Without byte fallback a run of unknown symbols is one <unk>, as SentencePiece
            // gives it (only unknown symbols emit <unk>).
            None if out.last() == Some(&self.unk_id) => {}
            None => out.push(self.unk_id),
        }
    }

    /// openpi PaligemmaTokenizer: `encode(clean(prompt), bos) + encode("\n")`, right-padded
    /// with 0 (or truncated) to `max_len`; returns ids and the real-token mask.
    pub fn tokenize_prompt(&self, prompt: &str, max_len: usize) -> (Vec<u32>, Vec<bool>) {
        let mut ids = vec![self.bos_id];
        ids.extend(self.encode(&clean_prompt(prompt)));
        ids.extend(self.encode("\n"));
        ids.truncate(max_len);
        let n = ids.len();
        ids.resize(max_len, 0);
        let mask = (0..max_len).map(|i| i < n).collect();
        (ids, mask)
    }
}

/// A writer for small SentencePiece models: tests and smoke runs of tiny checkpoints (such as
/// the golden pi0_tiny, which ships without a tokenizer) need one; real checkpoints use
/// PaliGemma's own `paligemma_tokenizer.model`.
pub mod fixture {
    use super::{BYTE, CONTROL, NORMAL, UNKNOWN};

    fn varint(mut v: u64, out: &mut Vec<u8>) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return;
            }
            out.push(b | 0x80);
        }
    }

    pub(crate) fn field_bytes(field: u64, payload: &[u8], out: &mut Vec<u8>) {
        varint(field << 3 | 2, out);
        varint(payload.len() as u64, out);
        out.extend_from_slice(payload);
    }

    pub(crate) fn field_varint(field: u64, v: u64, out: &mut Vec<u8>) {
        varint(field << 3, out);
        varint(v, out);
    }

    /// A small Gemma-like SentencePiece BPE model: `<pad>`=0, `<eos>`=1, `<bos>`=2, `<unk>`=3,
    /// then byte pieces, then normal pieces with scores.
    pub fn tiny_model_bytes() -> Vec<u8> {
        let pieces = ["\n", "▁", "p", "i", "c", "k", "u", "t", "h", "e", "b", "o", "w", "l", "pi", "ck", "pick", "▁u", "▁up", "th", "▁th", "▁the", "ow", "bow", "bowl", "▁bowl"];
        model_bytes(&pieces.map(String::from))
    }

    /// A Gemma-layout BPE model (`<pad>`, `<eos>`, `<bos>`, `<unk>`, 256 byte pieces, then
    /// `normal` with falling scores, so earlier pieces merge first).
    pub fn model_bytes(normal: &[String]) -> Vec<u8> {
        let mut pieces: Vec<(String, f32, i32)> = vec![
            ("<pad>".into(), 0.0, CONTROL),
            ("<eos>".into(), 0.0, CONTROL),
            ("<bos>".into(), 0.0, CONTROL),
            ("<unk>".into(), 0.0, UNKNOWN),
        ];
        for b in 0..=255u32 {
            pieces.push((format!("<0x{b:02X}>"), 0.0, BYTE));
        }
        for (i, p) in normal.iter().enumerate() {
            pieces.push((p.clone(), -(i as f32), NORMAL));
        }
        let mut out = Vec::new();
        for (text, score, kind) in pieces {
            let mut p = Vec::new();
            field_bytes(1, text.as_bytes(), &mut p);
            varint(2 << 3 | 5, &mut p);
            p.extend_from_slice(&score.to_le_bytes());
            field_varint(3, kind as u64, &mut p);
            field_bytes(1, &p, &mut out);
        }
        let mut trainer = Vec::new();
        field_varint(3, 2, &mut trainer); // BPE
        field_varint(35, 1, &mut trainer); // byte_fallback, which byte pieces need
        field_varint(40, 3, &mut trainer);
        field_varint(41, 2, &mut trainer);
        field_bytes(2, &trainer, &mut out);
        let mut norm = Vec::new();
        field_bytes(1, b"identity", &mut norm);
        field_varint(3, 0, &mut norm); // add_dummy_prefix = false, as in Gemma
        field_varint(4, 0, &mut norm); // remove_extra_whitespaces = false, as in Gemma
        field_bytes(3, &norm, &mut out);
        out
    }
}

/// A SentencePiece BPE model whose vocabulary is the words of `texts` (after openpi's prompt
/// cleaning), for models trained here from scratch: each word, with and without its leading
/// `▁`, is one token, reached through merges of its prefixes; the characters are pieces and
/// anything else falls back to bytes. The result is a real `.model` file: the policy loads it
/// like PaliGemma's.
pub fn vocabulary_model(texts: &[String]) -> Vec<u8> {
    let mut words: Vec<String> = texts.iter().flat_map(|t| clean_prompt(t).split(' ').filter(|w| !w.is_empty()).map(str::to_string).collect::<Vec<_>>()).collect();
    words.sort();
    words.dedup();
    let mut pieces: Vec<String> = vec!["\n".into(), "\u{2581}".into()];
    let mut seen: std::collections::HashSet<String> = pieces.iter().cloned().collect();
    let mut add = |p: String, pieces: &mut Vec<String>| {
        if seen.insert(p.clone()) {
            pieces.push(p);
        }
    };
    for w in &words {
        for c in w.chars() {
            add(c.to_string(), &mut pieces);
        }
    }
    // Prefixes, shortest first, so each merge step extends the word by one character.
    let longest = words.iter().map(|w| w.chars().count() + 1).max().unwrap_or(0);
    for len in 2..=longest {
        for w in &words {
            for form in [w.clone(), format!("\u{2581}{w}")] {
                let chars: Vec<char> = form.chars().collect();
                if chars.len() >= len {
                    add(chars[..len].iter().collect(), &mut pieces);
                }
            }
        }
    }
    // Longer pieces score higher: the BPE loop merges the longest known prefix first.
    pieces.reverse();
    let (control, rest): (Vec<String>, Vec<String>) = pieces.into_iter().partition(|p| p == "\n" || p == "\u{2581}");
    let mut ordered = rest;
    ordered.extend(control);
    fixture::model_bytes(&ordered)
}

#[cfg(test)]
mod tests {
    use super::fixture::*;
    use super::*;

    #[test]
    fn prompt_is_cleaned_bos_prefixed_newline_terminated_and_padded() {
        let tok = Tokenizer::from_bytes(&tiny_model_bytes()).unwrap();
        let id = |s: &str| tok.pieces[s].0;
        assert_eq!(tok.encode("pick up the bowl"), vec![id("pick"), id("▁up"), id("▁the"), id("▁bowl")]);
        let (ids, mask) = tok.tokenize_prompt("  pick_up\nthe bowl ", 8);
        assert_eq!(&ids[..6], &[2, id("pick"), id("▁up"), id("▁the"), id("▁bowl"), id("\n")]);
        assert_eq!(&ids[6..], &[0, 0]);
        assert_eq!(mask, vec![true, true, true, true, true, true, false, false]);
        // Out-of-vocabulary characters fall back to their UTF-8 bytes.
        assert_eq!(tok.encode("é"), vec![4 + 0xC3, 4 + 0xA9]);
    }

    #[test]
    fn vocabulary_model_gives_one_token_per_known_word() {
        let texts = vec!["pick up the alphabet soup and place it in the basket".to_string(), "pick up the ketchup".to_string()];
        let tok = Tokenizer::from_bytes(&vocabulary_model(&texts)).unwrap();
        let (ids, mask) = tok.tokenize_prompt("pick up the ketchup and place it in the basket", 16);
        // BOS, 10 words, newline.
        assert_eq!(mask.iter().filter(|&&m| m).count(), 12, "{ids:?}");
        let the = tok.encode(" the");
        assert_eq!(the.len(), 1);
        assert_eq!(tok.encode("the").len(), 1);
        assert_ne!(tok.encode("the"), the);
        // An unknown word still tokenizes (characters, then bytes).
        assert!(tok.encode("zebra!").len() >= 5);
    }

    /// The merge loop as first written here: rescan every adjacent pair for the best merge,
    /// O(n^2). Kept only as the reference the queue-based `encode` must agree with.
    fn encode_by_rescanning(tok: &Tokenizer, text: &str) -> Vec<u32> {
        let mut syms = tok.symbols(&tok.normalize(text));
        let mut rev_merge: HashMap<String, (String, String)> = HashMap::new();
        loop {
            let mut best: Option<(usize, f32)> = None;
            for i in 0..syms.len().saturating_sub(1) {
                if syms[i].1 || syms[i + 1].1 {
                    continue;
                }
                if let Some(&(_, score, _)) = tok.pieces.get(&format!("{}{}", syms[i].0, syms[i + 1].0)) {
                    if best.is_none_or(|(_, s)| score > s) {
                        best = Some((i, score));
                    }
                }
            }
            let Some((i, _)) = best else { break };
            let (right, _) = syms.remove(i + 1);
            let left = std::mem::take(&mut syms[i].0);
            let merged = format!("{left}{right}");
            if tok.pieces.get(&merged).is_some_and(|p| p.2 == UNUSED) {
                rev_merge.insert(merged.clone(), (left, right));
            }
            syms[i].0 = merged;
        }
        let mut out = Vec::new();
        for (s, _) in &syms {
            tok.emit(s, &rev_merge, &mut out);
        }
        out
    }

    #[test]
    fn the_merge_queue_gives_what_rescanning_gives() {
        let texts: Vec<String> = ["pick up the alphabet soup and place it in the basket", "put the bowl on the plate", "open the top drawer of the cabinet"]
            .map(String::from)
            .to_vec();
        let models = [Tokenizer::from_bytes(&tiny_model_bytes()).unwrap(), Tokenizer::from_bytes(&vocabulary_model(&texts)).unwrap()];
        // Random texts from the models' characters, words and noise, seeded: ties, repeats
        // ("aaaa"), spaces and bytes the vocabulary lacks.
        let alphabet: Vec<&str> = vec!["pick", " ", "up", "the", "bowl", "a", "p", "l", "e", "t", "  ", "é", "_", "\n", "o", "w", "soup", "basket", "x", "9"];
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut rand = |n: usize| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % n as u64) as usize
        };
        let mut checked = 0;
        for _ in 0..2000 {
            let len = rand(40);
            let text: String = (0..len).map(|_| alphabet[rand(alphabet.len())]).collect();
            for tok in &models {
                assert_eq!(tok.encode(&text), encode_by_rescanning(tok, &text), "{text:?}");
                checked += 1;
            }
        }
        assert_eq!(checked, 4000);
        // Long texts too (the rescanning reference is quadratic, so a few thousand characters).
        let long = texts.join(" ").repeat(30);
        for tok in &models {
            assert_eq!(tok.encode(&long), encode_by_rescanning(tok, &long));
        }
    }

    #[test]
    fn unigram_models_are_refused() {
        let mut bytes = tiny_model_bytes();
        let mut trainer = Vec::new();
        field_varint(3, 1, &mut trainer);
        field_bytes(2, &trainer, &mut bytes); // a later field overrides: protobuf semantics
        assert!(Tokenizer::from_bytes(&bytes).unwrap_err().to_string().contains("BPE"));
    }
}
