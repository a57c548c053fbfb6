//! SimWorld's device state: the apps' data ([`PhoneData`], what success checks judge) and the
//! UI state around it ([`UiState`]: back stack, focus, drafts, scroll positions, dialogs,
//! device time).
//!
//! The device clock is frozen at [`TODAY`] [`NOW_HOUR`]:[`NOW_MINUTE`], as AndroidWorld
//! freezes its emulator's clock, so "today" and "tomorrow" in instructions are well defined.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The frozen calendar date of every SimWorld device.
pub const TODAY: Date = Date {
    year: 2026,
    month: 10,
    day: 15,
};
/// The frozen wall-clock time shown in the status bar.
pub const NOW_HOUR: u8 = 9;
pub const NOW_MINUTE: u8 = 41;

/// A calendar date.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Date {
    pub year: u16,
    pub month: u8,
    pub day: u8,
}

const MONTHS: [&str; 12] = [
    "Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec",
];
const WEEKDAYS: [&str; 7] = ["Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun"];

impl Date {
    pub fn new(year: u16, month: u8, day: u8) -> Date {
        Date { year, month, day }
    }

    fn is_leap(year: u16) -> bool {
        (year.is_multiple_of(4) && !year.is_multiple_of(100)) || year.is_multiple_of(400)
    }

    pub fn days_in_month(year: u16, month: u8) -> u8 {
        match month {
            1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
            4 | 6 | 9 | 11 => 30,
            _ if Date::is_leap(year) => 29,
            _ => 28,
        }
    }

    /// Days since 1970-01-01 (civil-from-days inverse, valid for the Gregorian calendar).
    pub fn to_days(self) -> i64 {
        let (y, m, d) = (
            i64::from(self.year),
            i64::from(self.month),
            i64::from(self.day),
        );
        let y = if m <= 2 { y - 1 } else { y };
        let era = y.div_euclid(400);
        let yoe = y - era * 400;
        let mp = (m + 9) % 12;
        let doy = (153 * mp + 2) / 5 + d - 1;
        let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
        era * 146_097 + doe - 719_468
    }

    pub fn from_days(days: i64) -> Date {
        let z = days + 719_468;
        let era = z.div_euclid(146_097);
        let doe = z - era * 146_097;
        let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
        let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
        let mp = (5 * doy + 2) / 153;
        let d = doy - (153 * mp + 2) / 5 + 1;
        let m = if mp < 10 { mp + 3 } else { mp - 9 };
        let y = yoe + era * 400 + i64::from(m <= 2);
        Date::new(y as u16, m as u8, d as u8)
    }

    pub fn add_days(self, n: i64) -> Date {
        Date::from_days(self.to_days() + n)
    }

    /// 0 = Monday.
    pub fn weekday(self) -> usize {
        // 1970-01-01 was a Thursday (index 3).
        (self.to_days() + 3).rem_euclid(7) as usize
    }

    /// `2026-10-15`.
    pub fn iso(self) -> String {
        format!("{:04}-{:02}-{:02}", self.year, self.month, self.day)
    }

    /// `Thu, Oct 15 2026`.
    pub fn long(self) -> String {
        format!(
            "{}, {} {} {}",
            WEEKDAYS[self.weekday()],
            MONTHS[usize::from(self.month.clamp(1, 12)) - 1],
            self.day,
            self.year
        )
    }

    /// `October 15` style, for instructions.
    pub fn spoken(self) -> String {
        const FULL: [&str; 12] = [
            "January",
            "February",
            "March",
            "April",
            "May",
            "June",
            "July",
            "August",
            "September",
            "October",
            "November",
            "December",
        ];
        format!(
            "{} {}",
            FULL[usize::from(self.month.clamp(1, 12)) - 1],
            self.day
        )
    }

    /// Parses `YYYY-MM-DD` (what the calendar's date field takes).
    pub fn parse_iso(s: &str) -> Option<Date> {
        let mut it = s.trim().splitn(3, '-');
        let y: u16 = it.next()?.parse().ok()?;
        let m: u8 = it.next()?.parse().ok()?;
        let d: u8 = it.next()?.parse().ok()?;
        ((1..=12).contains(&m) && d >= 1 && d <= Date::days_in_month(y, m))
            .then_some(Date::new(y, m, d))
    }
}

/// A time of day, minute resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Time {
    pub hour: u8,
    pub minute: u8,
}

impl Time {
    pub fn new(hour: u8, minute: u8) -> Time {
        Time { hour, minute }
    }

    /// `07:30`.
    pub fn hhmm(self) -> String {
        format!("{:02}:{:02}", self.hour, self.minute)
    }

    /// Parses `H:MM` or `HH:MM` (24-hour).
    pub fn parse(s: &str) -> Option<Time> {
        let (h, m) = s.trim().split_once(':')?;
        let (h, m): (u8, u8) = (h.trim().parse().ok()?, m.trim().parse().ok()?);
        (h < 24 && m < 60).then_some(Time::new(h, m))
    }

    pub fn minutes(self) -> u32 {
        u32::from(self.hour) * 60 + u32::from(self.minute)
    }

    pub fn from_minutes(m: u32) -> Time {
        let m = m % (24 * 60);
        Time::new((m / 60) as u8, (m % 60) as u8)
    }
}

/// Screen-timeout choices, in seconds.
pub const SCREEN_TIMEOUTS: [u32; 6] = [15, 30, 60, 120, 300, 600];

/// System settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub wifi: bool,
    pub bluetooth: bool,
    pub airplane: bool,
    pub mobile_data: bool,
    /// 0–100.
    pub brightness: u8,
    pub adaptive_brightness: bool,
    pub dark_theme: bool,
    pub do_not_disturb: bool,
    pub vibrate: bool,
    /// 0–10.
    pub ring_volume: u8,
    pub screen_timeout_s: u32,
    pub battery_saver: bool,
    pub location: bool,
    pub device_name: String,
    pub model: String,
    pub android_version: String,
    pub build_number: String,
}

impl Default for Settings {
    fn default() -> Settings {
        Settings {
            wifi: true,
            bluetooth: false,
            airplane: false,
            mobile_data: true,
            brightness: 60,
            adaptive_brightness: false,
            dark_theme: false,
            do_not_disturb: false,
            vibrate: true,
            ring_volume: 6,
            screen_timeout_s: 60,
            battery_saver: false,
            location: true,
            device_name: "Pixel 6".into(),
            model: "Pixel 6".into(),
            android_version: "13".into(),
            build_number: "TQ3A.230805.001".into(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Alarm {
    pub id: u32,
    pub time: Time,
    pub label: String,
    pub enabled: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timer {
    pub id: u32,
    pub seconds: u32,
    pub running: bool,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Stopwatch {
    pub running: bool,
    /// Accumulated milliseconds while paused; while running, the device time it started at.
    pub elapsed_ms: u64,
    pub started_at_ms: Option<u64>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Clock {
    pub alarms: Vec<Alarm>,
    pub timers: Vec<Timer>,
    pub stopwatch: Stopwatch,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    pub id: u32,
    pub first: String,
    pub last: String,
    /// As typed; compare with [`normalize_phone`].
    pub phone: String,
    pub email: String,
}

impl Contact {
    pub fn full_name(&self) -> String {
        if self.last.is_empty() {
            self.first.clone()
        } else {
            format!("{} {}", self.first, self.last)
        }
    }
}

/// Digits only, with a leading `+1` country code dropped: how phone numbers are compared.
pub fn normalize_phone(s: &str) -> String {
    let digits: String = s.chars().filter(char::is_ascii_digit).collect();
    match digits.strip_prefix('1') {
        Some(rest) if digits.len() == 11 => rest.to_string(),
        _ => digits,
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub outgoing: bool,
    pub text: String,
    /// Minutes before the frozen "now" (larger is older).
    pub minutes_ago: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Thread {
    pub id: u32,
    /// The other party's number; the UI shows the contact name when one matches.
    pub number: String,
    pub messages: Vec<Message>,
}

impl Thread {
    pub fn last(&self) -> Option<&Message> {
        self.messages.last()
    }

    /// Minutes since the thread's last message (`u32::MAX` for an empty thread).
    pub fn age(&self) -> u32 {
        self.last().map_or(u32::MAX, |m| m.minutes_ago)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Event {
    pub id: u32,
    pub title: String,
    pub date: Date,
    pub start: Time,
    pub duration_min: u32,
    pub description: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Note {
    pub id: u32,
    pub folder: String,
    pub title: String,
    pub body: String,
    /// Creation order; larger is newer.
    pub created: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct File {
    /// Folder name under the storage root (`Download`, `Documents`, …).
    pub folder: String,
    pub name: String,
    pub size_kb: u32,
    /// Modification order; larger is newer.
    pub modified: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Expense {
    pub id: u32,
    pub name: String,
    /// In cents, so that sums are exact.
    pub amount_cents: u64,
    pub category: String,
    pub note: String,
}

/// Formats cents as `12.50`.
pub fn format_cents(cents: u64) -> String {
    format!("{}.{:02}", cents / 100, cents % 100)
}

/// Parses `12`, `12.5`, `12.50`, `$12.50` into cents.
pub fn parse_cents(s: &str) -> Option<u64> {
    let s = s.trim().trim_start_matches('$').replace(',', "");
    let (whole, frac) = match s.split_once('.') {
        Some((w, f)) => (w, f),
        None => (s.as_str(), ""),
    };
    if whole.is_empty() && frac.is_empty() {
        return None;
    }
    let whole: u64 = if whole.is_empty() {
        0
    } else {
        whole.parse().ok()?
    };
    let frac: u64 = match frac.len() {
        0 => 0,
        1 => frac.parse::<u64>().ok()? * 10,
        2 => frac.parse().ok()?,
        _ => return None,
    };
    Some(whole * 100 + frac)
}

/// Which runtime permissions each app has been granted (apps absent need none).
pub type Permissions = BTreeMap<String, bool>;

/// Every app's data: what a task's success check judges.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PhoneData {
    pub settings: Settings,
    pub clock: Clock,
    pub contacts: Vec<Contact>,
    pub threads: Vec<Thread>,
    pub events: Vec<Event>,
    pub notes: Vec<Note>,
    pub note_folders: Vec<String>,
    pub files: Vec<File>,
    pub file_folders: Vec<String>,
    pub expenses: Vec<Expense>,
    pub clipboard: Option<String>,
    /// App package -> permission granted.
    pub permissions: Permissions,
    /// Next id for any new row (shared counter keeps ids unique across apps).
    pub next_id: u32,
}

impl PhoneData {
    pub fn fresh_id(&mut self) -> u32 {
        self.next_id += 1;
        self.next_id
    }

    pub fn contact_for_number(&self, number: &str) -> Option<&Contact> {
        let n = normalize_phone(number);
        self.contacts
            .iter()
            .find(|c| normalize_phone(&c.phone) == n)
    }

    /// The name the messaging app shows for a number.
    pub fn display_name(&self, number: &str) -> String {
        self.contact_for_number(number)
            .map_or_else(|| number.to_string(), Contact::full_name)
    }

    /// Threads ordered as the messaging app lists them, most recent first.
    pub fn threads_by_recency(&self) -> Vec<&Thread> {
        let mut t: Vec<&Thread> = self.threads.iter().collect();
        t.sort_by_key(|t| (t.age(), t.id));
        t
    }

    /// Contacts in the order the contacts app lists them.
    pub fn contacts_sorted(&self) -> Vec<&Contact> {
        let mut c: Vec<&Contact> = self.contacts.iter().collect();
        c.sort_by_key(|c| (c.full_name().to_lowercase(), c.id));
        c
    }

    pub fn events_on(&self, date: Date) -> Vec<&Event> {
        let mut e: Vec<&Event> = self.events.iter().filter(|e| e.date == date).collect();
        e.sort_by_key(|e| (e.start, e.id));
        e
    }

    /// Notes of a folder (`None`: all), newest first, as the notes app lists them.
    pub fn notes_in(&self, folder: Option<&str>) -> Vec<&Note> {
        let mut n: Vec<&Note> = self
            .notes
            .iter()
            .filter(|n| folder.is_none_or(|f| n.folder == f))
            .collect();
        n.sort_by_key(|n| std::cmp::Reverse((n.created, n.id)));
        n
    }

    /// Files of a folder in name order, as the file manager lists them.
    pub fn files_in(&self, folder: &str) -> Vec<&File> {
        let mut f: Vec<&File> = self.files.iter().filter(|f| f.folder == folder).collect();
        f.sort_by_key(|f| f.name.to_lowercase());
        f
    }

    /// Expenses newest first.
    pub fn expenses_listed(&self) -> Vec<&Expense> {
        let mut e: Vec<&Expense> = self.expenses.iter().collect();
        e.sort_by_key(|e| std::cmp::Reverse(e.id));
        e
    }

    pub fn newest_note_created(&self) -> u32 {
        self.notes.iter().map(|n| n.created).max().unwrap_or(0)
    }
}

/// Whether a contact matches the search text (name words, or digits of the number).
pub fn contact_matches(c: &Contact, query: &str) -> bool {
    let q = query.trim().to_lowercase();
    if q.is_empty() {
        return true;
    }
    if c.full_name().to_lowercase().contains(&q) {
        return true;
    }
    let digits = normalize_phone(&q);
    q.chars()
        .all(|ch| ch.is_ascii_digit() || " +-().".contains(ch))
        && !digits.is_empty()
        && normalize_phone(&c.phone).contains(&digits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates() {
        assert_eq!(TODAY.weekday(), 3, "2026-10-15 is a Thursday");
        assert_eq!(TODAY.long(), "Thu, Oct 15 2026");
        assert_eq!(TODAY.add_days(17), Date::new(2026, 11, 1));
        assert_eq!(Date::from_days(TODAY.to_days()), TODAY);
        assert_eq!(Date::parse_iso("2026-02-29"), None);
        assert_eq!(Date::parse_iso(" 2028-02-29"), Some(Date::new(2028, 2, 29)));
        assert_eq!(Date::new(1970, 1, 1).to_days(), 0);
    }

    #[test]
    fn money_and_phones() {
        assert_eq!(parse_cents("12.5"), Some(1250));
        assert_eq!(parse_cents("$1,003.07"), Some(100_307));
        assert_eq!(parse_cents("7"), Some(700));
        assert_eq!(parse_cents("1.234"), None);
        assert_eq!(parse_cents("abc"), None);
        assert_eq!(format_cents(100_307), "1003.07");
        assert_eq!(normalize_phone("+1 (415) 555-0134"), "4155550134");
        assert_eq!(normalize_phone("415-555-0134"), "4155550134");
    }

    #[test]
    fn times() {
        assert_eq!(Time::parse("7:05"), Some(Time::new(7, 5)));
        assert_eq!(Time::parse("24:00"), None);
        assert_eq!(Time::from_minutes(25 * 60 + 3).hhmm(), "01:03");
    }
}
