//! The strict-or-counting parser of the building system's per-minute CSV exports,
//! aligned into a dense day × 1440 grid (rules on [`load_minute_csv`]).

use std::collections::BTreeMap;

use super::date::{format_minute, parse_time_of_day, time_format_label, Date};
use super::error::RecordError;
use super::quality::{
    ColumnQuality, DateRepairBlock, DateRepairReport, DayCount, FieldCountRows, FileQuality,
    FormatCount, PlausibleRange, ValueCount,
};
use super::MINUTES_PER_DAY;

/// What to do with a row that cannot be placed (wrong field count, bad date or time,
/// duplicate minute, out of order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum BadRowPolicy {
    /// Stop at the first such row with an error naming file, line (and column).
    Error,
    /// Drop the row (out-of-order rows: keep them at their timestamp) and count it in the
    /// file's [`FileQuality`], by reason.
    DropAndCount,
}

/// Plausible range of a column; values outside it are set missing and counted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plausible {
    pub min: f64,
    pub max: f64,
    /// Categorical/count column: a non-integer value is implausible too.
    pub integer: bool,
    pub unit: &'static str,
}

impl Plausible {
    pub const fn range(min: f64, max: f64, unit: &'static str) -> Plausible {
        Plausible {
            min,
            max,
            integer: false,
            unit,
        }
    }
    pub const fn integer(min: f64, max: f64, unit: &'static str) -> Plausible {
        Plausible {
            min,
            max,
            integer: true,
            unit,
        }
    }
    fn accepts(&self, v: f64) -> bool {
        v >= self.min && v <= self.max && (!self.integer || v.fract() == 0.0)
    }
}

/// Which columns a minute file must have and which plausibility rules apply to them.
#[derive(Clone, Copy, Debug)]
pub struct TableSpec {
    /// What the file is, for messages (`room`, `pump`, `heat pump`).
    pub kind: &'static str,
    /// Columns (after `date,time`) that must be in the header, by name, any order.
    pub required: &'static [&'static str],
    /// Plausible ranges by column name; other columns are only checked for being numbers.
    pub ranges: &'static [(&'static str, Plausible)],
}

/// Repair of dates from the row position (used for `heatpump_1.csv.gz`, whose export lost
/// the date of its last 5,760 rows and repeated the label `2021-08-17` on the 1,440 rows of
/// 2021-08-18).
///
/// Applied only when the evidence is unambiguous: the file has exactly `days.len() × 1440`
/// data lines, all with the right field count and a valid time, line *i*'s time is minute
/// *i mod 1440*, at least half of the rows state the date their position gives, and every
/// row that disagrees states either no valid date or a date that is an earlier day of the
/// list (a repeated label). Then each such row takes the date of its position and is counted
/// (`date_repair`). Otherwise nothing is repaired, the reason is recorded, and the ordinary
/// rules (bad date / duplicate minute) drop and count those rows.
#[derive(Clone, Debug)]
pub struct DateRepair<'a> {
    /// The days the file is expected to cover, in file order.
    pub days: &'a [Date],
}

/// One per-minute file on a dense grid: for each column, `days × 1440` values, day-major,
/// `NaN` where missing. O(1) access.
#[derive(Clone, Debug)]
pub struct MinuteTable {
    file: String,
    columns: Vec<String>,
    days: Vec<Date>,
    /// column-major blocks of `days.len() * 1440` values
    data: Vec<f32>,
}

/// A room file (`history/room_N.csv.gz`) parsed onto its grid.
pub type RoomTable = MinuteTable;

impl MinuteTable {
    /// The file name used in messages.
    pub fn file(&self) -> &str {
        &self.file
    }
    /// Value columns (the header without `date,time`), in file order.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }
    /// Days covered by the grid (sorted). These are the table's own day indices.
    pub fn days(&self) -> &[Date] {
        &self.days
    }
    pub fn day_index(&self, day: Date) -> Option<usize> {
        self.days.binary_search(&day).ok()
    }
    pub fn column_index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
    /// A column's grid: `days().len() * 1440` values, index `day * 1440 + minute`, NaN = missing.
    pub fn column(&self, name: &str) -> Option<&[f32]> {
        self.column_index(name).map(|c| self.column_at(c))
    }
    pub fn column_at(&self, col: usize) -> &[f32] {
        let n = self.days.len() * MINUTES_PER_DAY;
        &self.data[col * n..(col + 1) * n]
    }
    /// One value; `None` where missing. Panics if `col`, `day` or `minute` is out of range.
    pub fn value(&self, col: usize, day: usize, minute: usize) -> Option<f64> {
        assert!(minute < MINUTES_PER_DAY && day < self.days.len());
        let v = self.column_at(col)[day * MINUTES_PER_DAY + minute];
        (!v.is_nan()).then_some(f64::from(v))
    }
}

/// The columns of a room file that the record uses (any order; other columns are kept too).
pub const ROOM_REQUIRED: &[&str] = &[
    "FCU_temp_feedback",
    "FCU_onoff_feedback",
    "FCU_fan_feedback",
    "waterflow",
    "supply_temp",
    "return_temp",
    "occupant_num",
    "room_temp1",
    "room_RH1",
    "room_temp2",
    "room_RH2",
];

/// Plausible ranges of room columns. Water temperatures: 3..40 °C (a chilled-water loop
/// without glycol cannot run below about 3 °C; the heat pump never reported below 5 °C).
/// Air: 5..45 °C, RH 0..100 %. Pressures and `differential_pressure` are unchecked (units
/// not documented by the source).
pub const ROOM_RANGES: &[(&str, Plausible)] = &[
    ("FCU_temp_setpoint", Plausible::range(10.0, 35.0, "°C")),
    (
        "FCU_temp_setpoint_feedback",
        Plausible::range(10.0, 35.0, "°C"),
    ),
    ("FCU_temp_feedback", Plausible::range(5.0, 45.0, "°C")),
    ("FCU_onoff_setpoint", Plausible::integer(0.0, 1.0, "")),
    ("FCU_onoff_feedback", Plausible::integer(0.0, 1.0, "")),
    ("FCU_fan_setpoint", Plausible::integer(0.0, 3.0, "")),
    ("FCU_fan_feedback", Plausible::integer(0.0, 3.0, "")),
    ("FCU_lock_feedback", Plausible::integer(0.0, 1.0, "")),
    (
        "waterflow",
        Plausible::range(0.0, 50.0, "(unit not documented)"),
    ),
    ("supply_temp", Plausible::range(3.0, 40.0, "°C")),
    ("return_temp", Plausible::range(3.0, 40.0, "°C")),
    ("occupant_num", Plausible::integer(0.0, 50.0, "people")),
    (
        "occupant_transform",
        Plausible::integer(-50.0, 50.0, "people"),
    ),
    ("room_temp1", Plausible::range(5.0, 45.0, "°C")),
    ("room_temp2", Plausible::range(5.0, 45.0, "°C")),
    ("room_RH1", Plausible::range(0.0, 100.0, "%")),
    ("room_RH2", Plausible::range(0.0, 100.0, "%")),
];

pub const ROOM_SPEC: TableSpec = TableSpec {
    kind: "room",
    required: ROOM_REQUIRED,
    ranges: ROOM_RANGES,
};

/// Pump file: power 0..30 kW (the meter reads ~9 kW while running, above the pump's rated
/// 3.0 kW, so the range is generous), frequency 0..60 Hz, outdoor temperature −40..55 °C.
pub const PUMP_SPEC: TableSpec = TableSpec {
    kind: "pump",
    required: &[
        "Active_power",
        "pump_onoff_feedback",
        "pump_frequency_feedback",
        "outdoor_temp",
    ],
    ranges: &[
        ("Active_power", Plausible::range(0.0, 30.0, "kW")),
        ("Reactive_power", Plausible::range(-30.0, 30.0, "kvar")),
        ("Apparent_power", Plausible::range(0.0, 30.0, "kVA")),
        ("pump_onoff_setpoint", Plausible::integer(0.0, 1.0, "")),
        ("pump_onoff_feedback", Plausible::integer(0.0, 1.0, "")),
        ("pump_frequency_setpoint", Plausible::range(0.0, 60.0, "Hz")),
        ("pump_frequency_feedback", Plausible::range(0.0, 60.0, "Hz")),
        ("outdoor_temp", Plausible::range(-40.0, 55.0, "°C")),
        ("original_ot", Plausible::range(-40.0, 60.0, "°C")),
        ("supply_pressure", Plausible::range(0.0, 2.0e6, "Pa")),
        ("return_pressure", Plausible::range(0.0, 2.0e6, "Pa")),
        ("return_temp", Plausible::range(3.0, 40.0, "°C")),
    ],
};

/// Heat pump file: supply water temperature 3..40 °C.
pub const HEATPUMP_SPEC: TableSpec = TableSpec {
    kind: "heat pump",
    required: &["heatpump_supplytemp_feedback"],
    ranges: &[(
        "heatpump_supplytemp_feedback",
        Plausible::range(3.0, 40.0, "°C"),
    )],
};

/// Parses a room file (`history/room_N.csv.gz` or `history-raw/room_N.csv.gz`, already
/// decompressed) with the rules of this module. `name` is used in messages and the report.
pub fn load_room_csv(
    name: &str,
    bytes: &[u8],
    policy: BadRowPolicy,
) -> Result<(RoomTable, FileQuality), RecordError> {
    load_minute_csv(name, bytes, &ROOM_SPEC, policy, None)
}

/// Checks that the whole text is UTF-8, naming the first bad line; strips a BOM.
pub(crate) fn utf8_text<'a>(file: &str, bytes: &'a [u8]) -> Result<&'a str, RecordError> {
    let text = std::str::from_utf8(bytes).map_err(|e| RecordError::Utf8 {
        file: file.to_string(),
        line: 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count(),
    })?;
    Ok(text.strip_prefix('\u{feff}').unwrap_or(text))
}

/// Lines with 1-based numbers, `\r` stripped, without the empty piece after a final newline.
pub(crate) fn numbered_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    let body = text.strip_suffix('\n').unwrap_or(text);
    body.split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(move |_| !text.is_empty())
}

/// The comma-separated cells of a line (a byte scan: the hot path of the loader).
pub(crate) struct Cells<'a> {
    s: &'a str,
    pos: usize,
    done: bool,
}

impl<'a> Cells<'a> {
    pub(crate) fn new(s: &'a str) -> Cells<'a> {
        Cells {
            s,
            pos: 0,
            done: false,
        }
    }
}

impl<'a> Iterator for Cells<'a> {
    type Item = &'a str;
    #[inline]
    fn next(&mut self) -> Option<&'a str> {
        if self.done {
            return None;
        }
        let rest = &self.s.as_bytes()[self.pos..];
        match rest.iter().position(|&b| b == b',') {
            Some(i) => {
                let cell = &self.s[self.pos..self.pos + i];
                self.pos += i + 1;
                Some(cell)
            }
            None => {
                self.done = true;
                Some(&self.s[self.pos..])
            }
        }
    }
}

/// `str::trim`, skipped when the cell has no surrounding whitespace (the common case).
#[inline]
fn trim_cell(c: &str) -> &str {
    match (c.as_bytes().first(), c.as_bytes().last()) {
        (Some(a), Some(b)) if a.is_ascii_graphic() && b.is_ascii_graphic() => c,
        _ => c.trim(),
    }
}

/// Parses a cell as a finite number. Plain decimals (`-12.345`, at most 15 significant
/// digits, no exponent) take a fast path that gives exactly what `str::parse::<f64>` gives
/// (an integer below 2^53 divided by an exact power of ten is correctly rounded); anything
/// else goes through `str::parse`. `None` for non-numbers and for `inf`/`NaN`.
#[inline]
pub(crate) fn parse_number(s: &str) -> Option<f64> {
    const POW10: [f64; 16] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
    ];
    let b = s.as_bytes();
    let (neg, digits) = match b.first() {
        Some(b'-') => (true, &b[1..]),
        Some(b'+') => (false, &b[1..]),
        _ => (false, b),
    };
    let mut mant: u64 = 0;
    let mut n_digits = 0usize;
    let mut frac_digits = 0usize;
    let mut seen_dot = false;
    let mut ok = !digits.is_empty();
    for &c in digits {
        match c {
            b'0'..=b'9' => {
                mant = mant * 10 + u64::from(c - b'0');
                n_digits += 1;
                frac_digits += usize::from(seen_dot);
            }
            b'.' if !seen_dot => seen_dot = true,
            _ => {
                ok = false;
                break;
            }
        }
    }
    if ok && n_digits > 0 && n_digits <= 15 {
        let v = mant as f64 / POW10[frac_digits];
        return Some(if neg { -v } else { v });
    }
    s.parse::<f64>().ok().filter(|v| v.is_finite())
}

pub(crate) fn field_count(line: &str) -> usize {
    line.bytes().filter(|&b| b == b',').count() + 1
}

/// Distinct-value counter with a cap, so a column full of garbage cannot blow up the report.
#[derive(Default)]
struct Distinct {
    map: BTreeMap<String, usize>,
    overflow: usize,
}
const MAX_DISTINCT: usize = 32;
impl Distinct {
    fn add(&mut self, s: &str) {
        if let Some(c) = self.map.get_mut(s) {
            *c += 1;
        } else if self.map.len() < MAX_DISTINCT {
            self.map.insert(s.to_string(), 1);
        } else {
            self.overflow += 1;
        }
    }
    fn into_counts(self) -> (Vec<ValueCount>, usize) {
        let mut v: Vec<ValueCount> = self
            .map
            .into_iter()
            .map(|(value, count)| ValueCount { value, count })
            .collect();
        v.sort_by(|a, b| b.count.cmp(&a.count).then_with(|| a.value.cmp(&b.value)));
        (v, self.overflow)
    }
}

struct RowRef<'a> {
    line: usize,
    text: &'a str,
    date: Option<Date>,
    date_raw: &'a str,
    minute: u16,
}

const MAX_EXAMPLES: usize = 8;

/// Parses a per-minute export (`date,time,<numeric columns...>`) of the building system into
/// a dense day × 1440 grid, with its [`FileQuality`]. Used for the room, pump and heat pump files.
///
/// Rules, in the order they are applied to each data line (1-based line numbers, the header
/// is line 1):
///
/// 1. A blank line is skipped and counted (`blank_lines`).
/// 2. A line whose number of comma-separated fields differs from the header's:
///    [`BadRowPolicy::Error`] → [`RecordError::FieldCount`]; `DropAndCount` → dropped,
///    counted by the number of fields found.
/// 3. Column 1 must be a date (`2021-08-10`, `2021/8/7`, `2021/08/11`), column 2 a time
///    (`0:00`, `09:00`): otherwise `BadDate`/`BadTime` or dropped and counted with the
///    distinct bad strings. (Optionally, before this rule drops a row, the positional date
///    repair of [`DateRepair`] may give it its date; see there.)
/// 4. A second row for a (day, minute) already given: `DuplicateMinute`, or the later row
///    is dropped and counted (the first one in file order wins).
/// 5. A row earlier than the row before it: `OutOfOrder`, or kept at its own timestamp
///    and counted (`out_of_order_kept`): the grid is indexed by timestamp, so order does
///    not matter for the values.
/// 6. Each value cell (cells are trimmed): empty → missing, counted `empty`; not a finite
///    number (`P_sup error`, `None`, `nan`) → missing, counted `non_numeric` with the
///    distinct strings and their counts; a number outside the column's plausible range
///    ([`Plausible`]) or not an integer where the column is categorical → missing, counted
///    `implausible` (with the smallest and largest such value). Cells are never errors:
///    a dirty cell costs one value, not the row.
/// 7. The grid spans the sorted distinct days of the kept rows, 00:00..23:59 each; minutes
///    with no row are missing and counted (`missing_minutes`, per day).
///
/// Under [`BadRowPolicy::Error`] rules 2–3 are checked in a first pass over the file and
/// rules 4–5 in a second, so the error names the first offending line of the first pass
/// that finds one.
pub fn load_minute_csv(
    file: &str,
    bytes: &[u8],
    spec: &TableSpec,
    policy: BadRowPolicy,
    repair: Option<DateRepair<'_>>,
) -> Result<(MinuteTable, FileQuality), RecordError> {
    let text = utf8_text(file, bytes)?;
    let mut lines = numbered_lines(text);
    let expected_header = || {
        format!(
            "`date,time` then the {} columns {}",
            spec.kind,
            spec.required.join(", ")
        )
    };
    let Some((_, header_line)) = lines.next() else {
        return Err(RecordError::Empty {
            file: file.to_string(),
            expected: expected_header(),
        });
    };
    let header: Vec<&str> = header_line.split(',').map(str::trim).collect();
    if header.len() < 2
        || !header[0].eq_ignore_ascii_case("date")
        || !header[1].eq_ignore_ascii_case("time")
    {
        return Err(RecordError::Header {
            file: file.to_string(),
            expected: format!(
                "`date` in column 1 and `time` in column 2 ({})",
                expected_header()
            ),
            found: header_line.to_string(),
        });
    }
    let columns: Vec<String> = header[2..].iter().map(|s| s.to_string()).collect();
    for (i, c) in columns.iter().enumerate() {
        if columns[..i].contains(c) {
            return Err(RecordError::Header {
                file: file.to_string(),
                expected: format!("each column name once (`{c}` is repeated)"),
                found: header_line.to_string(),
            });
        }
    }
    let missing: Vec<&str> = spec
        .required
        .iter()
        .copied()
        .filter(|r| !columns.iter().any(|c| c == r))
        .collect();
    if !missing.is_empty() {
        return Err(RecordError::Header {
            file: file.to_string(),
            expected: format!("the {} columns {} (missing)", spec.kind, missing.join(", ")),
            found: header_line.to_string(),
        });
    }
    let n_fields = header.len();
    let ncols = columns.len();

    let mut q = FileQuality {
        file: file.to_string(),
        ..FileQuality::default()
    };
    let mut field_counts: BTreeMap<usize, usize> = BTreeMap::new();
    let mut bad_dates = Distinct::default();
    let mut bad_times = Distinct::default();
    let mut date_formats: BTreeMap<String, usize> = BTreeMap::new();
    let mut time_formats: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut rows: Vec<RowRef<'_>> = Vec::new();
    let mut dropped_before_dates = 0usize;

    // Pass 1: field counts, dates, times.
    for (line, l) in lines {
        if l.trim().is_empty() {
            q.blank_lines += 1;
            continue;
        }
        q.data_lines += 1;
        let found = field_count(l);
        if found != n_fields {
            if policy == BadRowPolicy::Error {
                return Err(RecordError::FieldCount {
                    file: file.to_string(),
                    line,
                    expected: n_fields,
                    found,
                });
            }
            *field_counts.entry(found).or_default() += 1;
            dropped_before_dates += 1;
            if q.examples.len() < MAX_EXAMPLES {
                q.examples.push(format!(
                    "line {line}: {found} fields, expected {n_fields} (dropped)"
                ));
            }
            continue;
        }
        let mut it = l.splitn(3, ',');
        let d = it.next().unwrap_or("");
        let t = it.next().unwrap_or("");
        let date = Date::parse(d);
        if date.is_none() && policy == BadRowPolicy::Error {
            return Err(RecordError::BadDate {
                file: file.to_string(),
                line,
                column: 1,
                value: d.to_string(),
            });
        }
        let Some(minute) = parse_time_of_day(t) else {
            if policy == BadRowPolicy::Error {
                return Err(RecordError::BadTime {
                    file: file.to_string(),
                    line,
                    column: 2,
                    value: t.to_string(),
                });
            }
            bad_times.add(t.trim());
            dropped_before_dates += 1;
            if q.examples.len() < MAX_EXAMPLES {
                q.examples
                    .push(format!("line {line}, column 2: bad time `{t}` (dropped)"));
            }
            continue;
        };
        if let Some(label) = Date::format_label(d) {
            *date_formats.entry(label).or_default() += 1;
        }
        *time_formats.entry(time_format_label(t)).or_default() += 1;
        rows.push(RowRef {
            line,
            text: l,
            date,
            date_raw: d,
            minute,
        });
    }

    // Positional date repair (see `DateRepair`).
    if let Some(rep) = repair {
        if policy == BadRowPolicy::DropAndCount {
            q.date_repair = Some(positional_date_repair(
                &mut rows,
                rep.days,
                dropped_before_dates,
            ));
        }
    }

    // Rows without a valid date are dropped now (strict mode has returned already).
    rows.retain(|r| {
        if r.date.is_some() {
            return true;
        }
        bad_dates.add(r.date_raw.trim());
        if q.examples.len() < MAX_EXAMPLES {
            q.examples.push(format!(
                "line {}, column 1: bad date `{}` (dropped)",
                r.line, r.date_raw
            ));
        }
        false
    });

    let mut days: Vec<Date> = rows.iter().filter_map(|r| r.date).collect();
    days.sort_unstable();
    days.dedup();
    let n_days = days.len();
    let n = n_days * MINUTES_PER_DAY;
    let mut data = vec![f32::NAN; ncols * n];
    let mut placed_line = vec![0u32; n];
    let ranges: Vec<Option<Plausible>> = columns
        .iter()
        .map(|c| spec.ranges.iter().find(|(k, _)| k == c).map(|(_, p)| *p))
        .collect();

    struct ColAcc {
        values: usize,
        empty: usize,
        non_numeric: usize,
        bad: Distinct,
        implausible: usize,
        imp_min: f64,
        imp_max: f64,
    }
    let mut acc: Vec<ColAcc> = (0..ncols)
        .map(|_| ColAcc {
            values: 0,
            empty: 0,
            non_numeric: 0,
            bad: Distinct::default(),
            implausible: 0,
            imp_min: f64::INFINITY,
            imp_max: f64::NEG_INFINITY,
        })
        .collect();

    // Pass 2: place rows, parse cells.
    let mut prev: Option<(usize, Date, u16)> = None;
    for r in &rows {
        let date = r.date.expect("rows without dates were removed");
        let di = days.binary_search(&date).expect("day is in the list");
        let key = di * MINUTES_PER_DAY + usize::from(r.minute);
        if placed_line[key] != 0 {
            if policy == BadRowPolicy::Error {
                return Err(RecordError::DuplicateMinute {
                    file: file.to_string(),
                    line: r.line,
                    first_line: placed_line[key] as usize,
                    when: format!("{date} {}", format_minute(usize::from(r.minute))),
                });
            }
            q.dropped.duplicate_minute += 1;
            if q.examples.len() < MAX_EXAMPLES {
                q.examples.push(format!(
                    "line {}: duplicate of {} {} (line {}) (dropped)",
                    r.line,
                    date,
                    format_minute(usize::from(r.minute)),
                    placed_line[key]
                ));
            }
            continue;
        }
        if let Some((pkey, pdate, pmin)) = prev {
            if key < pkey {
                if policy == BadRowPolicy::Error {
                    return Err(RecordError::OutOfOrder {
                        file: file.to_string(),
                        line: r.line,
                        date,
                        time: format_minute(usize::from(r.minute)),
                        prev_date: pdate,
                        prev_time: format_minute(usize::from(pmin)),
                    });
                }
                q.out_of_order_kept += 1;
            }
        }
        prev = Some((key, date, r.minute));
        placed_line[key] = r.line as u32;
        q.rows_used += 1;
        for (c, cell) in Cells::new(r.text).skip(2).enumerate() {
            let a = &mut acc[c];
            let cell = trim_cell(cell);
            if cell.is_empty() {
                a.empty += 1;
                continue;
            }
            match parse_number(cell) {
                Some(v) => {
                    if let Some(p) = ranges[c] {
                        if !p.accepts(v) {
                            a.implausible += 1;
                            a.imp_min = a.imp_min.min(v);
                            a.imp_max = a.imp_max.max(v);
                            continue;
                        }
                    }
                    a.values += 1;
                    data[c * n + key] = v as f32;
                }
                _ => {
                    a.non_numeric += 1;
                    a.bad.add(cell);
                }
            }
        }
    }

    if n_days == 0 {
        return Err(RecordError::NoRows {
            file: file.to_string(),
            reason: format!(
                "{} data lines, {} dropped",
                q.data_lines,
                q.data_lines - q.rows_used
            ),
        });
    }

    // Report.
    q.dropped.wrong_field_count = field_counts.values().sum();
    q.dropped.field_counts_found = field_counts
        .into_iter()
        .map(|(fields, rows)| FieldCountRows { fields, rows })
        .collect();
    q.dropped.expected_fields = n_fields;
    let (v, o) = bad_dates.into_counts();
    q.dropped.bad_date = v.iter().map(|x| x.count).sum::<usize>() + o;
    q.dropped.bad_date_values = v;
    let (v, o) = bad_times.into_counts();
    q.dropped.bad_time = v.iter().map(|x| x.count).sum::<usize>() + o;
    q.dropped.bad_time_values = v;
    q.date_formats = date_formats
        .into_iter()
        .map(|(format, rows)| FormatCount { format, rows })
        .collect();
    q.time_formats = time_formats
        .into_iter()
        .map(|(format, rows)| FormatCount {
            format: format.to_string(),
            rows,
        })
        .collect();
    q.days = days.clone();
    for (d, day) in days.iter().enumerate() {
        let m = placed_line[d * MINUTES_PER_DAY..(d + 1) * MINUTES_PER_DAY]
            .iter()
            .filter(|&&l| l == 0)
            .count();
        if m > 0 {
            q.missing_minutes += m;
            q.missing_minutes_by_day.push(DayCount {
                day: *day,
                count: m,
            });
        }
    }
    q.columns = acc
        .into_iter()
        .enumerate()
        .map(|(c, a)| {
            let (bad, overflow) = a.bad.into_counts();
            ColumnQuality {
                name: columns[c].clone(),
                column: c + 3,
                values: a.values,
                empty: a.empty,
                non_numeric: a.non_numeric,
                non_numeric_values: bad,
                non_numeric_other_values: overflow,
                implausible: a.implausible,
                plausible_range: ranges[c].map(|p| PlausibleRange {
                    min: p.min,
                    max: p.max,
                    integer: p.integer,
                    unit: p.unit.to_string(),
                }),
                implausible_min: (a.implausible > 0).then_some(a.imp_min),
                implausible_max: (a.implausible > 0).then_some(a.imp_max),
                missing: n - a.values,
            }
        })
        .collect();

    Ok((
        MinuteTable {
            file: file.to_string(),
            columns,
            days,
            data,
        },
        q,
    ))
}

fn positional_date_repair(
    rows: &mut [RowRef<'_>],
    days: &[Date],
    dropped_before: usize,
) -> DateRepairReport {
    let mut rep = DateRepairReport::default();
    let fail = |mut rep: DateRepairReport, reason: String| {
        rep.applied = false;
        rep.reason = reason;
        rep
    };
    let expected = days.len() * MINUTES_PER_DAY;
    if dropped_before > 0 {
        return fail(
            rep,
            format!("{dropped_before} rows had a wrong field count or a bad time"),
        );
    }
    if rows.len() != expected {
        return fail(
            rep,
            format!(
                "{} rows, but {} days × 1440 = {expected} expected",
                rows.len(),
                days.len()
            ),
        );
    }
    let mut agree = 0usize;
    for (i, r) in rows.iter().enumerate() {
        if usize::from(r.minute) != i % MINUTES_PER_DAY {
            return fail(
                rep,
                format!(
                    "line {}: time {} is not minute {} of its day by position",
                    r.line,
                    format_minute(usize::from(r.minute)),
                    i % MINUTES_PER_DAY
                ),
            );
        }
        let k = i / MINUTES_PER_DAY;
        match r.date {
            Some(d) if d == days[k] => agree += 1,
            Some(d) if days[..k].contains(&d) => {}
            None => {}
            Some(d) => {
                return fail(
                    rep,
                    format!(
                        "line {}: states {d}, position gives {} (not a repeated earlier day)",
                        r.line, days[k]
                    ),
                )
            }
        }
    }
    if 2 * agree < rows.len() {
        return fail(
            rep,
            format!(
                "only {agree} of {} rows state the date their position gives",
                rows.len()
            ),
        );
    }
    rep.applied = true;
    rep.reason = "rows in exact minute order, one block of 1440 per expected day".to_string();
    for (i, r) in rows.iter_mut().enumerate() {
        let k = i / MINUTES_PER_DAY;
        if r.date == Some(days[k]) {
            continue;
        }
        let stated = if r.date.is_some() {
            rep.relabelled_rows += 1;
            r.date_raw.trim().to_string()
        } else {
            rep.empty_or_bad_date_rows += 1;
            r.date_raw.trim().to_string()
        };
        match rep.blocks.last_mut() {
            Some(b) if b.assigned == days[k] && b.stated == stated && b.last_line + 1 == r.line => {
                b.last_line = r.line;
                b.rows += 1;
            }
            _ => rep.blocks.push(DateRepairBlock {
                first_line: r.line,
                last_line: r.line,
                stated,
                assigned: days[k],
                rows: 1,
            }),
        }
        r.date = Some(days[k]);
    }
    rep
}
