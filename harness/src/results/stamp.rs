//! What every result is stamped with besides the protocol: git revision, UTC time, and the
//! content hash of the files it was made from (checkpoints, init states).

use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

/// `git rev-parse --short=12 HEAD` of the checkout the binary was built from, with `-dirty`
/// when it had uncommitted changes; `unknown` outside a git checkout. Embedded at build time
/// (`build.rs`), so a result names the code that produced it.
pub fn git_revision() -> String {
    env!("GEOPREDICT_GIT_REVISION").to_string()
}

pub fn unix_now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

/// Unix time in seconds with its fraction (as records' `started_at`).
pub fn unix_now_f64() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// `YYYY-MM-DDTHH:MM:SSZ` for a Unix time (proleptic Gregorian, days-from-civil inverse).
pub fn utc_iso(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_revision_is_the_commit_built_from() {
        let rev = git_revision();
        let out = std::process::Command::new("git").arg("-C").arg(env!("CARGO_MANIFEST_DIR")).args(["rev-parse", "--short=12", "HEAD"]).output().unwrap();
        if !out.status.success() {
            assert_eq!(rev, "unknown");
            return;
        }
        let head = String::from_utf8_lossy(&out.stdout).trim().to_string();
        assert!(rev == head || rev == format!("{head}-dirty"), "embedded {rev}, checkout at {head}");
    }

    #[test]
    fn utc_iso_known_instants() {
        assert_eq!(utc_iso(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_iso(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_iso(1_796_985_296), "2026-12-11T10:34:56Z");
    }
}

/// sha256 (12 hex) over files, in order, each as its name, length and bytes.
pub fn files_hash(files: &[std::path::PathBuf]) -> Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for path in files {
        let mut f = std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
        h.update(path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().as_bytes());
        h.update(f.metadata()?.len().to_le_bytes());
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
    }
    Ok(h.finalize().iter().take(6).map(|b| format!("{b:02x}")).collect())
}
