//! The seeded content of a SimWorld device before a task adds its own: contacts, message
//! threads, events, notes, files, expenses and alarms — the "noise" rows around a task's
//! targets that must survive it — plus per-instance layout (jitter, launcher order).

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::apps::ui::Jitter;
use super::apps::{App, Realism};
use super::state::*;

pub const FIRST_NAMES: &[&str] = &[
    "Olivia",
    "Liam",
    "Emma",
    "Noah",
    "Ava",
    "Elijah",
    "Sophia",
    "James",
    "Isabella",
    "Lucas",
    "Mia",
    "Mateo",
    "Amelia",
    "Benjamin",
    "Harper",
    "Henry",
    "Evelyn",
    "Theodore",
    "Abigail",
    "Jack",
    "Emily",
    "Levi",
    "Ella",
    "Alexander",
    "Chloe",
    "Daniel",
    "Grace",
    "Samuel",
    "Nora",
    "Owen",
    "Zoe",
    "Caleb",
    "Hannah",
    "Ryan",
    "Layla",
    "Nathan",
    "Aria",
    "Isaac",
    "Priya",
    "Wei",
    "Fatima",
    "Diego",
    "Yuki",
    "Omar",
    "Ingrid",
    "Kofi",
    "Mei",
    "Ravi",
    "Sofia",
    "Tariq",
];

pub const LAST_NAMES: &[&str] = &[
    "Smith",
    "Johnson",
    "Williams",
    "Brown",
    "Jones",
    "Garcia",
    "Miller",
    "Davis",
    "Rodriguez",
    "Martinez",
    "Hernandez",
    "Lopez",
    "Gonzalez",
    "Wilson",
    "Anderson",
    "Thomas",
    "Taylor",
    "Moore",
    "Jackson",
    "Martin",
    "Lee",
    "Perez",
    "Thompson",
    "White",
    "Harris",
    "Clark",
    "Lewis",
    "Robinson",
    "Walker",
    "Young",
    "Allen",
    "King",
    "Wright",
    "Scott",
    "Nguyen",
    "Hill",
    "Patel",
    "Kim",
    "Chen",
    "Okafor",
    "Novak",
    "Rossi",
    "Silva",
    "Tanaka",
    "Kowalski",
    "Haddad",
];

pub const WORDS: &[&str] = &[
    "apple", "river", "garden", "window", "planet", "coffee", "silver", "forest", "candle",
    "bridge", "harbor", "meadow", "pencil", "rocket", "violet", "summer", "winter", "orange",
    "castle", "jungle", "marble", "pepper", "copper", "lantern", "falcon", "saddle", "velvet",
    "timber", "quartz", "breeze",
];

pub const EVENT_TITLES: &[&str] = &[
    "Dentist appointment",
    "Team standup",
    "Lunch with Sam",
    "Yoga class",
    "Project review",
    "Doctor visit",
    "Book club",
    "Piano lesson",
    "Car service",
    "Budget meeting",
    "Gym session",
    "Parent-teacher meeting",
    "Haircut",
    "Flight to Denver",
    "Coffee with Mia",
    "Interview",
    "Birthday party",
    "Code review",
    "Volunteer shift",
    "Farmers market",
];

pub const NOTE_TITLES: &[&str] = &[
    "Groceries",
    "Packing list",
    "Meeting notes",
    "Gift ideas",
    "Recipes to try",
    "Workout plan",
    "Books to read",
    "Trip itinerary",
    "Passwords hint",
    "Garden plan",
    "Podcast list",
    "Weekly goals",
    "Movie night",
    "Budget draft",
    "Quotes",
    "Home repairs",
];

pub const NOTE_SENTENCES: &[&str] = &[
    "Remember to call the landlord about the heater.",
    "Buy oat milk, eggs, spinach and coffee beans.",
    "Ask about the quarterly numbers before Friday.",
    "Try the lemon pasta recipe this weekend.",
    "Pack chargers, passport and the blue jacket.",
    "Water the tomatoes every other day.",
    "Finish chapter four of the novel.",
    "Book a table for six at the Italian place.",
    "Renew the library card online.",
    "Send the slides to the design team.",
];

pub const NOTE_FOLDERS: &[&str] = &["Personal", "Work", "Ideas", "Archive"];

pub const FILE_FOLDERS: &[&str] = &["Download", "Documents", "Pictures", "Music", "DCIM"];

pub const FILE_STEMS: &[&str] = &[
    "invoice",
    "report",
    "holiday",
    "resume",
    "receipt",
    "scan",
    "playlist",
    "budget",
    "ticket",
    "contract",
    "photo",
    "notes",
    "slides",
    "manual",
    "statement",
    "itinerary",
    "menu",
    "lease",
];

pub const FILE_EXTS: &[&str] = &["pdf", "jpg", "png", "mp3", "txt", "docx", "xlsx", "zip"];

pub const EXPENSE_NAMES: &[&str] = &[
    "Groceries",
    "Coffee",
    "Bus pass",
    "Dinner out",
    "Movie tickets",
    "Electricity bill",
    "Phone bill",
    "Gym membership",
    "Books",
    "Taxi",
    "Pharmacy",
    "Lunch",
    "Gas",
    "Haircut",
    "Concert",
    "Parking",
    "Internet",
    "Snacks",
    "Shoes",
    "Gift",
];

pub const EXPENSE_CATEGORIES: &[&str] = &[
    "Food",
    "Transport",
    "Bills",
    "Entertainment",
    "Health",
    "Shopping",
    "Other",
];

pub const MESSAGE_TEXTS: &[&str] = &[
    "Are we still on for tonight?",
    "Running ten minutes late, sorry!",
    "Can you send me the address?",
    "Happy birthday! Hope you have a great day.",
    "Thanks for dinner yesterday.",
    "Did you see the game last night?",
    "The package arrived this morning.",
    "Let me know when you are free to talk.",
    "I left the keys under the mat.",
    "See you at the station at 6.",
    "Can you pick up some bread on the way?",
    "Meeting moved to Thursday.",
];

/// A US-style phone number `415-555-01xx` (555 numbers are reserved for fiction).
pub fn phone_number(rng: &mut ChaCha8Rng) -> String {
    let area = [206, 312, 415, 512, 617, 646, 702, 808][rng.random_range(0..8)];
    format!("{area}-555-{:04}", rng.random_range(100..10_000))
}

pub fn pick<'a>(rng: &mut ChaCha8Rng, pool: &'a [&'a str]) -> &'a str {
    pool.choose(rng).copied().unwrap_or("item")
}

/// A unique full name not already among `taken` (first, last).
pub fn fresh_name(rng: &mut ChaCha8Rng, taken: &[(String, String)]) -> (String, String) {
    loop {
        let first = pick(rng, FIRST_NAMES).to_string();
        let last = pick(rng, LAST_NAMES).to_string();
        if !taken.iter().any(|(f, l)| *f == first && *l == last) {
            return (first, last);
        }
    }
}

/// Generates the base content of a device.
pub fn generate(rng: &mut ChaCha8Rng, realism: &Realism) -> PhoneData {
    let mut d = PhoneData {
        settings: Settings {
            wifi: rng.random_bool(0.7),
            bluetooth: rng.random_bool(0.4),
            brightness: rng.random_range(25..=85),
            dark_theme: rng.random_bool(0.2),
            ring_volume: rng.random_range(2..=8),
            screen_timeout_s: *[30u32, 60, 120].choose(rng).unwrap_or(&60),
            device_name: format!("{}'s Pixel", pick(rng, FIRST_NAMES)),
            ..Settings::default()
        },
        note_folders: NOTE_FOLDERS.iter().map(|s| s.to_string()).collect(),
        file_folders: FILE_FOLDERS.iter().map(|s| s.to_string()).collect(),
        ..PhoneData::default()
    };
    d.settings.model = pick(rng, &["Pixel 6", "Pixel 7", "Pixel 8 Pro", "Pixel 7a"]).to_string();

    for app in App::ALL {
        if app.permission().is_some() {
            // Always draw, so the rest of the content does not depend on the realism knobs.
            let draw: f64 = rng.random();
            let granted = draw >= realism.permission_rate;
            d.permissions.insert(app.package().to_string(), granted);
        }
    }

    let mut taken = Vec::new();
    for _ in 0..rng.random_range(14..=26) {
        let (first, last) = fresh_name(rng, &taken);
        taken.push((first.clone(), last.clone()));
        let id = d.fresh_id();
        let email = if rng.random_bool(0.5) {
            format!(
                "{}.{}@example.com",
                first.to_lowercase(),
                last.to_lowercase()
            )
        } else {
            String::new()
        };
        d.contacts.push(Contact {
            id,
            first,
            last,
            phone: phone_number(rng),
            email,
        });
    }

    let n_threads = rng.random_range(4..=8);
    for i in 0..n_threads {
        let number = if rng.random_bool(0.7) && !d.contacts.is_empty() {
            let c = &d.contacts[rng.random_range(0..d.contacts.len())];
            c.phone.clone()
        } else {
            phone_number(rng)
        };
        if d.threads
            .iter()
            .any(|t| normalize_phone(&t.number) == normalize_phone(&number))
        {
            continue;
        }
        let base = 30 + i * 200 + rng.random_range(0..150);
        let mut messages = Vec::new();
        let n = rng.random_range(1..=4);
        for k in 0..n {
            messages.push(Message {
                outgoing: rng.random_bool(0.4),
                text: pick(rng, MESSAGE_TEXTS).to_string(),
                minutes_ago: base + (n - k) * 7,
            });
        }
        let id = d.fresh_id();
        d.threads.push(Thread {
            id,
            number,
            messages,
        });
    }

    for _ in 0..rng.random_range(8..=16) {
        let id = d.fresh_id();
        d.events.push(Event {
            id,
            title: pick(rng, EVENT_TITLES).to_string(),
            date: TODAY.add_days(rng.random_range(-3..=10)),
            start: Time::new(
                rng.random_range(7..=19),
                *[0u8, 15, 30, 45].choose(rng).unwrap_or(&0),
            ),
            duration_min: *[30u32, 45, 60, 90].choose(rng).unwrap_or(&60),
            description: String::new(),
        });
    }

    let mut titles: Vec<&str> = NOTE_TITLES.to_vec();
    titles.shuffle(rng);
    for (i, title) in titles.iter().take(rng.random_range(5..=10)).enumerate() {
        let id = d.fresh_id();
        d.notes.push(Note {
            id,
            folder: pick(rng, NOTE_FOLDERS).to_string(),
            title: title.to_string(),
            body: pick(rng, NOTE_SENTENCES).to_string(),
            created: i as u32 + 1,
        });
    }

    let mut modified = 0;
    for folder in FILE_FOLDERS {
        for _ in 0..rng.random_range(2..=9) {
            let name = format!(
                "{}_{}.{}",
                pick(rng, FILE_STEMS),
                rng.random_range(1..100),
                pick(rng, FILE_EXTS)
            );
            if d.files
                .iter()
                .any(|f| f.folder == *folder && f.name == name)
            {
                continue;
            }
            modified += 1;
            d.files.push(File {
                folder: folder.to_string(),
                name,
                size_kb: rng.random_range(12..8_000),
                modified,
            });
        }
    }

    for _ in 0..rng.random_range(6..=16) {
        let id = d.fresh_id();
        d.expenses.push(Expense {
            id,
            name: pick(rng, EXPENSE_NAMES).to_string(),
            amount_cents: rng.random_range(150..20_000),
            category: pick(rng, EXPENSE_CATEGORIES).to_string(),
            note: String::new(),
        });
    }

    for _ in 0..rng.random_range(1..=4) {
        let id = d.fresh_id();
        let time = Time::new(
            rng.random_range(5..=22),
            *[0u8, 15, 30, 45].choose(rng).unwrap_or(&0),
        );
        if d.clock.alarms.iter().any(|a| a.time == time) {
            continue;
        }
        d.clock.alarms.push(Alarm {
            id,
            time,
            label: if rng.random_bool(0.5) {
                pick(
                    rng,
                    &["Wake up", "Gym", "Meds", "Walk the dog", "School run"],
                )
                .to_string()
            } else {
                String::new()
            },
            enabled: rng.random_bool(0.6),
        });
    }
    d
}

/// Per-instance layout jitter.
pub fn jitter(rng: &mut ChaCha8Rng) -> Jitter {
    Jitter {
        bar: rng.random_range(-12..=24),
        row: rng.random_range(-10..=26),
        side: rng.random_range(-8..=28),
        top: rng.random_range(0..=40),
    }
}

/// The launcher's icon order for this instance (a phone's home screen is personal).
pub fn home_layout(rng: &mut ChaCha8Rng) -> Vec<App> {
    let mut apps = App::ALL.to_vec();
    apps.shuffle(rng);
    apps.truncate(rng.random_range(4..=6));
    apps
}
