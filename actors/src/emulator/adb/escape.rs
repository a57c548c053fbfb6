//! Turning text the model typed into one device command that types exactly that text and runs
//! nothing else.
//!
//! Printable ASCII goes through `input text`, single-quoted for the device shell (a `'` closes
//! the quote, is escaped, and reopens it: `'\''`; inside single quotes nothing — `;`, `$()`,
//! backticks, `\` — is special) with spaces written as `%s`, which is how `input text` spells
//! a space. Anything else (newlines, tabs, non-ASCII, a literal `%s` that `input text` would
//! turn into a space) goes as base64 in an ADBKeyboard broadcast (`am broadcast -a
//! ADB_INPUT_B64 --es msg …`): the base64 alphabet has no shell metacharacters, and the IME
//! types the decoded UTF-8 (on real devices ADBKeyboard must be installed and selected).
//! Either way one action is one command, so one step on the device.

use base64::Engine;

/// POSIX single-quoting.
pub fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Whether `input text` can type `text` verbatim.
fn fits_input_text(text: &str) -> bool {
    !text.is_empty() && text.bytes().all(|b| (0x20..0x7f).contains(&b)) && !text.contains("%s")
}

/// The device command that types `text`.
pub fn type_command(text: &str) -> String {
    if fits_input_text(text) {
        format!("input text {}", quote(&text.replace(' ', "%s")))
    } else {
        let b64 = base64::engine::general_purpose::STANDARD.encode(text.as_bytes());
        format!("am broadcast -a ADB_INPUT_B64 --es msg {b64}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::simdevice::phone::decode_input_text;
    use crate::emulator::simdevice::shell::plain_words;

    const HOSTILE: &[&str] = &[
        "it's \"quoted\"",
        "a; reboot",
        "$(reboot)",
        "`id`",
        "x && rm -rf /sdcard || y | z & w",
        "line one\nline two; reboot",
        "tab\there",
        "naïve café — 日本語 🙂",
        "100%s sure",
        "back\\slash \\' '\\''",
        "$HOME ${PATH} $?",
        "# not a comment",
        "> /sdcard/out < in 2>&1",
        "'",
        " leading and trailing ",
    ];

    /// Each command parses as one plain command (no separator, no substitution), and the text
    /// it carries decodes to the original.
    #[test]
    fn hostile_text_is_one_literal_command() {
        for text in HOSTILE {
            let cmd = type_command(text);
            let words = plain_words(&cmd)
                .unwrap_or_else(|| panic!("{text:?} -> {cmd:?} is not one plain command"));
            let typed = match words.as_slice() {
                [input, t, arg] if input == "input" && t == "text" => decode_input_text(arg),
                [am, broadcast, _, action, _, msg, b64]
                    if am == "am"
                        && broadcast == "broadcast"
                        && action == "ADB_INPUT_B64"
                        && msg == "msg" =>
                {
                    String::from_utf8(
                        base64::engine::general_purpose::STANDARD
                            .decode(b64)
                            .unwrap(),
                    )
                    .unwrap()
                }
                other => panic!("{text:?} -> unexpected command {other:?}"),
            };
            assert_eq!(&typed, text, "{cmd}");
        }
        assert!(type_command("hello world").starts_with("input text 'hello%sworld'"));
        assert!(type_command("日本").starts_with("am broadcast"));
    }
}
