//! Errors of the record loader. Every message names the file and, where the problem is in
//! the file's text, the 1-based line and column and what was expected there.

use super::date::Date;

/// Why a record file (or the whole record) could not be loaded.
///
/// `file` is the name given by [`super::DataSource::describe`]: `embedded:<relative path>`
/// for the copy compiled into the binary, the full path for a user's directory, or the
/// name the caller passed to [`super::load_room_csv`].
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file the record needs is absent: not embedded under that name, or not present in
    /// the user's directory (for `x.csv.gz` the plain `x.csv` is also tried).
    #[error("{file}: file not found")]
    Missing { file: String },

    /// The file exists but reading it failed.
    #[error("{file}: cannot read: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },

    /// A `.gz` file that is not a valid gzip stream (or is truncated).
    #[error("{file}: not a valid gzip stream: {source}")]
    Gzip {
        file: String,
        #[source]
        source: std::io::Error,
    },

    /// The text is not UTF-8 at this line.
    #[error("{file}: line {line}: not valid UTF-8 text")]
    Utf8 { file: String, line: usize },

    /// The file has no header line.
    #[error("{file}: empty file: expected a header line ({expected})")]
    Empty { file: String, expected: String },

    /// The header (line 1) lacks a required column, repeats one, or the first columns are
    /// not the expected key columns.
    #[error("{file}: line 1 (header): expected {expected}; found `{found}`")]
    Header {
        file: String,
        expected: String,
        found: String,
    },

    /// A data row has a different number of comma-separated fields than the header.
    /// (With [`super::BadRowPolicy::DropAndCount`] such rows are dropped and counted instead.)
    #[error("{file}: line {line}: expected {expected} fields (as many as the header has), found {found}")]
    FieldCount {
        file: String,
        line: usize,
        expected: usize,
        found: usize,
    },

    /// The date cell does not hold a date (`YYYY-MM-DD` or `YYYY/M/D`).
    #[error("{file}: line {line}, column {column}: bad date `{value}`: expected YYYY-MM-DD or YYYY/M/D (e.g. 2021-08-10, 2021/8/7)")]
    BadDate {
        file: String,
        line: usize,
        column: usize,
        value: String,
    },

    /// The time cell does not hold a time of day (`H:MM` or `HH:MM`, 00:00..23:59).
    #[error("{file}: line {line}, column {column}: bad time `{value}`: expected H:MM or HH:MM between 0:00 and 23:59")]
    BadTime {
        file: String,
        line: usize,
        column: usize,
        value: String,
    },

    /// A cell of a strictly numeric file (weather, occupancy profile) is not a finite number.
    /// (In the building history, non-numeric cells are counted in the report, not errors.)
    #[error("{file}: line {line}, column {column} (`{column_name}`): expected a number, found `{value}`")]
    BadNumber {
        file: String,
        line: usize,
        column: usize,
        column_name: String,
        value: String,
    },

    /// Two rows for the same day and minute (strict policy only; otherwise the later row is
    /// dropped and counted).
    /// `when` is `2021-08-07 09:00` (or `09:00` in a one-day profile).
    #[error("{file}: line {line}: duplicate minute {when}: already given on line {first_line}")]
    DuplicateMinute {
        file: String,
        line: usize,
        first_line: usize,
        when: String,
    },

    /// A row earlier in time than the row before it (strict policy only; otherwise it is
    /// kept at its own timestamp and counted).
    #[error("{file}: line {line}: {date} {time} comes before the previous row ({prev_date} {prev_time}); expected rows in time order")]
    OutOfOrder {
        file: String,
        line: usize,
        date: Date,
        time: String,
        prev_date: Date,
        prev_time: String,
    },

    /// The file has the wrong number of data rows (the weather file must have 8,760).
    #[error("{file}: expected {expected} data rows, found {found}")]
    RowCount {
        file: String,
        expected: usize,
        found: usize,
    },

    /// The weather file's `HOUR` column is not the row's 0-based hour of the year.
    #[error(
        "{file}: line {line}, column {column} (`HOUR`): expected hour {expected}, found `{found}`"
    )]
    WeatherHour {
        file: String,
        line: usize,
        column: usize,
        expected: usize,
        found: String,
    },

    /// No data row of the file could be used (all dropped, or none there).
    #[error("{file}: no usable data rows ({reason})")]
    NoRows { file: String, reason: String },

    /// A day that the record does not contain.
    #[error("unknown day {day}: the record has {n} days: {list}", n = .available.len(), list = list_days(.available))]
    UnknownDay { day: Date, available: Vec<Date> },
}

fn list_days(days: &[Date]) -> String {
    days.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}
