//! What a checkpoint folder holds, read from disk: tensor names mapped to one canonical set
//! ([`checkpoint`]), which published layout a folder is and its config and norm stats
//! ([`layout`]), and PaliGemma's SentencePiece tokenizer ([`tokenizer`]). Imports `config` and
//! `preprocess` only.

pub mod checkpoint;
pub mod layout;
pub mod tokenizer;
