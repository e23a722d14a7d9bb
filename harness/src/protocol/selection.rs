//! The parsers of a run's selections that flags and training configs share: index lists
//! (`all`, `0,3,7`, `0-4`) and the row count of an `--init-states` `.npy` file.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

/// `all` → None; otherwise a sorted, de-duplicated list checked against `num_tasks`.
pub fn parse_tasks(arg: &str, num_tasks: usize) -> Result<Option<Vec<usize>>> {
    if arg == "all" {
        return Ok(None);
    }
    let mut out = Vec::new();
    for part in arg.split(',').map(str::trim) {
        let bad = || format!("bad --tasks {arg:?}: use `all`, `0,3,7` or `0-4`");
        let (lo, hi) = match part.split_once('-') {
            Some((a, b)) => (a.trim().parse::<usize>().with_context(bad)?, b.trim().parse::<usize>().with_context(bad)?),
            None => {
                let v = part.parse::<usize>().with_context(bad)?;
                (v, v)
            }
        };
        if lo > hi {
            bail!("bad --tasks range {part:?}: start is after end");
        }
        for t in lo..=hi {
            if t >= num_tasks {
                bail!("task index {t} is out of range: the suite has tasks 0..{}", num_tasks - 1);
            }
            if !out.contains(&t) {
                out.push(t);
            }
        }
    }
    Ok(Some(out))
}

/// Rows of a 2-D float64 .npy file, from its header (the data is read by the worker).
pub fn npy_rows(path: &PathBuf) -> Result<usize> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read --init-states {}", path.display()))?;
    let bad = || format!("--init-states {} is not a 2-D .npy array; save one with numpy.save", path.display());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!(bad());
    }
    let (hlen, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
    };
    let header = std::str::from_utf8(bytes.get(start..start + hlen).with_context(bad)?).with_context(bad)?;
    let shape = header.split("'shape':").nth(1).and_then(|s| s.split(')').next()).with_context(bad)?;
    let dims: Vec<usize> = shape
        .trim_start_matches([' ', '('])
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()
        .ok()
        .with_context(bad)?;
    if dims.len() != 2 {
        bail!(bad());
    }
    Ok(dims[0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_parse_lists_and_ranges() {
        assert_eq!(parse_tasks("all", 10).unwrap(), None);
        assert_eq!(parse_tasks("0,3,7", 10).unwrap(), Some(vec![0, 3, 7]));
        assert_eq!(parse_tasks("0-2,7,1", 10).unwrap(), Some(vec![0, 1, 2, 7]));
        assert!(parse_tasks("3-1", 10).is_err());
        assert!(parse_tasks("x", 10).unwrap_err().to_string().contains("bad --tasks"));
    }

    #[test]
    fn npy_header_gives_the_row_count() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.npy");
        let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (3, 47), }";
        let mut h = header.to_string();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(h.len() as u16).to_le_bytes());
        bytes.extend_from_slice(h.as_bytes());
        bytes.extend_from_slice(&vec![0u8; 3 * 47 * 8]);
        std::fs::write(&path, bytes).unwrap();
        assert_eq!(npy_rows(&path).unwrap(), 3);
        std::fs::write(&path, b"not numpy").unwrap();
        assert!(npy_rows(&path).unwrap_err().to_string().contains("not a 2-D .npy"));
    }
}
