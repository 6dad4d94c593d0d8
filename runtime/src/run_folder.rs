//! The one naming of run folders: `runs/<run.name>-s<seed>-<UTC time>`,
//! e.g. `runs/clustering-fgnn-s1-20261217-180801` (`fgrl train` and
//! `fgrl launch` without `--out`).

use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};

use crate::config::RunConfig;

/// The default folder of a new run of `cfg`, named with the current UTC time.
pub fn default_dir(cfg: &RunConfig) -> PathBuf {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    PathBuf::from("runs").join(format!(
        "{}-s{}-{}",
        cfg.run.name,
        cfg.run.seed,
        utc_stamp(secs)
    ))
}

/// `YYYYMMDD-HHMMSS` of a Unix time in UTC (proleptic Gregorian calendar).
pub(crate) fn utc_stamp(unix_secs: u64) -> String {
    let (days, rem) = (unix_secs / 86_400, unix_secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// The date of day `z` after 1970-01-01 (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_are_utc_calendar_times() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        assert_eq!(utc_stamp(1_797_530_881), "20261217-180801");
        // A leap day and the last second of a year.
        assert_eq!(utc_stamp(951_782_400), "20000229-000000");
        assert_eq!(utc_stamp(1_767_225_599), "20251231-235959");
    }
}
