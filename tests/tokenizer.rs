//! Our SentencePiece reader against the real `sentencepiece` library (PyPI): BPE models the
//! library trains with Gemma-like settings (byte fallback, split digits, user-defined pieces,
//! no dummy prefix) and with its default whitespace rules, on LIBERO's instructions plus
//! digits, punctuation, non-ASCII text and emoji, through `policy tokenize`.

mod common;

use std::collections::BTreeMap;
use std::process::Command;

use common::eval_ok;
use serde_json::Value;

#[test]
fn policy_tokenize_gives_what_sentencepiece_gives() {
    let tmp = tempfile::tempdir().unwrap();
    let python = geopredict_envs::pyenv::ensure_sentencepiece().unwrap().join("bin/python");
    let script = geopredict_envs::pyenv::project_root().join("envs/python/tools/sentencepiece_cases.py");
    let made = Command::new(python).arg(script).arg(tmp.path()).output().unwrap();
    assert!(made.status.success(), "sentencepiece_cases.py: {}", String::from_utf8_lossy(&made.stderr));
    let cases: Value = serde_json::from_str(&std::fs::read_to_string(tmp.path().join("cases.json")).unwrap()).unwrap();
    let mut by_model: BTreeMap<String, Vec<&Value>> = BTreeMap::new();
    for c in cases["cases"].as_array().unwrap() {
        by_model.entry(c["model"].as_str().unwrap().to_string()).or_default().push(c);
    }
    assert_eq!(by_model.len(), 2);
    let mut checked = 0;
    for (model, cases) in &by_model {
        let file = tmp.path().join(format!("{model}.model")).to_str().unwrap().to_string();
        for prompt in [false, true] {
            let mut args = vec!["policy".to_string(), "tokenize".into(), "--tokenizer".into(), file.clone()];
            if prompt {
                args.push("--prompt".into());
            }
            args.push("--".into());
            args.extend(cases.iter().map(|c| c["text"].as_str().unwrap().to_string()));
            let out = eval_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
            let lines: Vec<Value> = String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
            assert_eq!(lines.len(), cases.len());
            for (got, want) in lines.iter().zip(cases) {
                assert_eq!(got["text"], want["text"]);
                let (key, mask) = if prompt { ("prompt_ids", Some("prompt_mask")) } else { ("ids", None) };
                assert_eq!(got["ids"], want[key], "{model} {} of {:?}", if prompt { "prompt" } else { "encode" }, want["text"]);
                if let Some(m) = mask {
                    assert_eq!(got["mask"], want[m], "{model} prompt mask of {:?}", want["text"]);
                }
                checked += 1;
            }
        }
    }
    // Both models, every text, encode and prompt; the cases include the 40 LIBERO instructions.
    assert!(checked >= 4 * 50, "{checked} comparisons");
    let gemma = &by_model["gemma_like"];
    let byte_fallback = gemma.iter().find(|c| c["text"] == "日本語のテキスト ロボット").unwrap();
    assert!(byte_fallback["ids"].as_array().unwrap().len() > 8, "the Gemma-like model falls back to bytes");
}
