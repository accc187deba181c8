//! Calendar dates and times of day as they appear in the record.

use std::fmt;
use std::str::FromStr;

/// A calendar date (proleptic Gregorian), local time of the building.
///
/// The derived ordering is chronological (year, then month, then day).
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Debug, serde::Serialize)]
pub struct Date {
    pub year: u16,
    pub month: u8,
    pub day: u8,
}

/// Error of [`Date::from_str`]: the text is not a date in one of the accepted forms.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "invalid date `{value}`: expected YYYY-MM-DD or YYYY/M/D with a real calendar day \
     (e.g. 2021-08-10, 2021/8/7, 2021/08/11)"
)]
pub struct DateParseError {
    pub value: String,
}

fn is_leap(year: u16) -> bool {
    let y = u32::from(year);
    (y.is_multiple_of(4) && !y.is_multiple_of(100)) || y.is_multiple_of(400)
}

fn days_in_month(year: u16, month: u8) -> u8 {
    match month {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if is_leap(year) => 29,
        2 => 28,
        _ => 0,
    }
}

fn all_digits(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit())
}

impl Date {
    /// A validated date; `None` for a day that does not exist (2021-02-29, month 13, ...).
    pub fn new(year: u16, month: u8, day: u8) -> Option<Date> {
        if (1..=12).contains(&month) && day >= 1 && day <= days_in_month(year, month) {
            Some(Date { year, month, day })
        } else {
            None
        }
    }

    /// Parses `2021-08-10`, `2021/8/7`, `2021/08/11` (also `2021-8-7`): a four-digit year,
    /// a one- or two-digit month and day, one separator (`-` or `/`) used consistently.
    /// Surrounding whitespace is ignored. Returns `None` for anything else, including
    /// calendar days that do not exist.
    pub fn parse(s: &str) -> Option<Date> {
        let s = s.trim();
        let sep = if s.contains('-') { '-' } else { '/' };
        let mut parts = s.split(sep);
        let (y, m, d) = (parts.next()?, parts.next()?, parts.next()?);
        if parts.next().is_some()
            || y.len() != 4
            || !(1..=2).contains(&m.len())
            || !(1..=2).contains(&d.len())
            || !all_digits(y)
            || !all_digits(m)
            || !all_digits(d)
        {
            return None;
        }
        Date::new(y.parse().ok()?, m.parse().ok()?, d.parse().ok()?)
    }

    /// Day of the year, 1-based (January 1 = 1; 2021-08-07 = 219).
    pub fn day_of_year(&self) -> u32 {
        let before: u32 = (1..self.month)
            .map(|m| u32::from(days_in_month(self.year, m)))
            .sum();
        before + u32::from(self.day)
    }

    /// Days since 1970-01-01 (negative before). Used for distances between days.
    pub fn days_since_epoch(&self) -> i64 {
        // Howard Hinnant's days_from_civil.
        let m = i64::from(self.month);
        let y = i64::from(self.year) - i64::from(m <= 2);
        let era = y.div_euclid(400);
        let yoe = y - era * 400;
        let mp = (m + 9) % 12;
        let doy = (153 * mp + 2) / 5 + i64::from(self.day) - 1;
        let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
        era * 146_097 + doe - 719_468
    }

    /// ISO weekday: 1 = Monday ... 7 = Sunday (2021-08-07 was a Saturday = 6).
    pub fn iso_weekday(&self) -> u8 {
        // 1970-01-01 was a Thursday (4).
        ((self.days_since_epoch() + 3).rem_euclid(7) + 1) as u8
    }

    /// Saturday or Sunday.
    pub fn is_weekend(&self) -> bool {
        self.iso_weekday() >= 6
    }

    /// A label of the written form, for the report: `YYYY-MM-DD`, `YYYY/M/D`, `YYYY/MM/DD`, ...
    /// `None` when `s` does not parse.
    pub(crate) fn format_label(s: &str) -> Option<String> {
        Date::parse(s)?;
        let s = s.trim();
        let sep = if s.contains('-') { '-' } else { '/' };
        let mut parts = s.split(sep);
        let _y = parts.next()?;
        let m = parts.next()?;
        let d = parts.next()?;
        Some(format!(
            "YYYY{sep}{}{sep}{}",
            "M".repeat(m.len()),
            "D".repeat(d.len())
        ))
    }
}

impl fmt::Display for Date {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:04}-{:02}-{:02}", self.year, self.month, self.day)
    }
}

impl FromStr for Date {
    type Err = DateParseError;
    fn from_str(s: &str) -> Result<Date, DateParseError> {
        Date::parse(s).ok_or_else(|| DateParseError {
            value: s.to_string(),
        })
    }
}

/// Parses a time of day `H:MM` or `HH:MM` (`0:00`, `09:00`, `23:59`) into the minute of the
/// day 0..1440. Minutes must have two digits. Surrounding whitespace is ignored.
pub fn parse_time_of_day(s: &str) -> Option<u16> {
    let (h, m) = s.trim().split_once(':')?;
    if !(1..=2).contains(&h.len()) || m.len() != 2 || !all_digits(h) || !all_digits(m) {
        return None;
    }
    let (h, m): (u16, u16) = (h.parse().ok()?, m.parse().ok()?);
    (h < 24 && m < 60).then_some(h * 60 + m)
}

/// `HH:MM` for a minute of the day.
pub fn format_minute(minute: usize) -> String {
    format!("{:02}:{:02}", minute / 60, minute % 60)
}

pub(crate) fn time_format_label(s: &str) -> &'static str {
    match s.trim().split_once(':') {
        Some((h, _)) if h.len() == 1 => "H:MM",
        _ => "HH:MM",
    }
}
