//! A forgiving reader for the one object a policy writes in its `<Answer>`: strict JSON, or the
//! Python dict literal the SE-GA template shows (`{'action': 'click', 'position': [0.3, 0.66]}`).
//!
//! Neither serde_json (no single quotes, no `True`/`None`, no tuples, no trailing commas) nor
//! JSON5 (no Python literals) reads what models write, so this is a small recursive-descent
//! reader over the union of the two: single- or double-quoted strings with Python/JSON escapes,
//! `True`/`False`/`None` and `true`/`false`/`null`, lists and tuples, trailing commas, unquoted
//! keys and bare words. Numbers keep their source text so a coordinate becomes an `f32` in one
//! rounding (what makes rendered answers round-trip exactly). Nesting is capped, so hostile input
//! is an error rather than a stack overflow.

use thiserror::Error;

/// Deeper than any answer object needs; bounds recursion on inputs like `[[[[…`.
const MAX_DEPTH: usize = 32;

/// A value read from a model's answer.
#[derive(Clone, Debug, PartialEq)]
pub enum Literal {
    Str(String),
    /// A number as written (`0.3`, `-12`, `6.6e-1`).
    Num(String),
    Bool(bool),
    Null,
    /// A list or a tuple.
    List(Vec<Literal>),
    /// Key/value pairs in source order.
    Dict(Vec<(String, Literal)>),
}

impl Literal {
    /// The value under `key`, compared case-insensitively; the first of duplicate keys wins.
    pub fn get(&self, key: &str) -> Option<&Literal> {
        match self {
            Literal::Dict(pairs) => pairs
                .iter()
                .find(|(k, _)| k.trim().eq_ignore_ascii_case(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// A short name of the value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Literal::Str(_) => "a string",
            Literal::Num(_) => "a number",
            Literal::Bool(_) => "a boolean",
            Literal::Null => "None",
            Literal::List(_) => "a list",
            Literal::Dict(_) => "an object",
        }
    }
}

/// Where and why a literal did not read.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("{reason} at byte {offset}")]
pub struct LiteralError {
    /// Byte offset into the text given to [`parse_prefix`].
    pub offset: usize,
    pub reason: String,
}

/// Reads one value at the start of `text` (after whitespace) and returns it with the byte
/// offset just past it; whatever follows is left alone (the closing tag, trailing prose).
pub fn parse_prefix(text: &str) -> Result<(Literal, usize), LiteralError> {
    let mut reader = Reader {
        text,
        pos: 0,
        depth: 0,
    };
    reader.skip_ws();
    let value = reader.value()?;
    Ok((value, reader.pos))
}

struct Reader<'a> {
    text: &'a str,
    pos: usize,
    depth: usize,
}

impl<'a> Reader<'a> {
    fn rest(&self) -> &'a str {
        &self.text[self.pos..]
    }

    fn peek(&self) -> Option<char> {
        self.rest().chars().next()
    }

    fn bump(&mut self) -> Option<char> {
        let c = self.peek()?;
        self.pos += c.len_utf8();
        Some(c)
    }

    fn skip_ws(&mut self) {
        let trimmed = self.rest().trim_start();
        self.pos = self.text.len() - trimmed.len();
    }

    fn fail<T>(&self, reason: impl Into<String>) -> Result<T, LiteralError> {
        Err(LiteralError {
            offset: self.pos,
            reason: reason.into(),
        })
    }

    fn value(&mut self) -> Result<Literal, LiteralError> {
        match self.peek() {
            None => self.fail("expected a value, found the end of the text"),
            Some('{') => self.nested(Reader::dict),
            Some('[') => self.nested(|r| r.list(']')),
            Some('(') => self.nested(|r| r.list(')')),
            Some(q @ ('\'' | '"')) => self.string(q).map(Literal::Str),
            Some(c) if c.is_ascii_digit() || matches!(c, '-' | '+' | '.') => self.number(),
            Some(c) if c.is_alphabetic() || c == '_' => Ok(match self.word() {
                "True" | "true" => Literal::Bool(true),
                "False" | "false" => Literal::Bool(false),
                "None" | "null" | "none" => Literal::Null,
                word => Literal::Str(word.to_string()),
            }),
            Some(c) => self.fail(format!("unexpected {c:?}")),
        }
    }

    fn nested(
        &mut self,
        read: impl FnOnce(&mut Self) -> Result<Literal, LiteralError>,
    ) -> Result<Literal, LiteralError> {
        if self.depth >= MAX_DEPTH {
            return self.fail(format!("nested deeper than {MAX_DEPTH} levels"));
        }
        self.depth += 1;
        let value = read(self);
        self.depth -= 1;
        value
    }

    /// `{key: value, …}`; keys may be strings, bare words or numbers; a trailing comma is fine.
    fn dict(&mut self) -> Result<Literal, LiteralError> {
        self.bump();
        let mut pairs = Vec::new();
        loop {
            self.skip_ws();
            match self.peek() {
                Some('}') => {
                    self.bump();
                    return Ok(Literal::Dict(pairs));
                }
                Some(q @ ('\'' | '"')) => {
                    let key = self.string(q)?;
                    pairs.push((key, self.after_key()?));
                }
                Some(c) if c.is_alphanumeric() || c == '_' => {
                    let key = self.word().to_string();
                    pairs.push((key, self.after_key()?));
                }
                Some(c) => return self.fail(format!("expected a key or '}}', found {c:?}")),
                None => return self.fail("object not closed: expected '}'"),
            }
            self.skip_ws();
            match self.bump() {
                Some(',') => {}
                Some('}') => return Ok(Literal::Dict(pairs)),
                Some(c) => return self.fail(format!("expected ',' or '}}', found {c:?}")),
                None => return self.fail("object not closed: expected '}'"),
            }
        }
    }

    fn after_key(&mut self) -> Result<Literal, LiteralError> {
        self.skip_ws();
        match self.bump() {
            Some(':') => {}
            Some(c) => return self.fail(format!("expected ':' after a key, found {c:?}")),
            None => return self.fail("expected ':' after a key, found the end of the text"),
        }
        self.skip_ws();
        self.value()
    }

    /// `[a, b]` or `(a, b)`, trailing comma allowed.
    fn list(&mut self, close: char) -> Result<Literal, LiteralError> {
        self.bump();
        let mut items = Vec::new();
        loop {
            self.skip_ws();
            if self.peek() == Some(close) {
                self.bump();
                return Ok(Literal::List(items));
            }
            items.push(self.value()?);
            self.skip_ws();
            match self.bump() {
                Some(',') => {}
                Some(c) if c == close => return Ok(Literal::List(items)),
                Some(c) => return self.fail(format!("expected ',' or {close:?}, found {c:?}")),
                None => return self.fail(format!("list not closed: expected {close:?}")),
            }
        }
    }

    /// A quoted string with JSON and Python escapes; an unknown escape keeps its backslash, as
    /// Python does. A quote that is not followed by what may follow a string (`,` `:` `}` `]`
    /// `)` or the end) is text, not the end: models write `'Don't allow'` unescaped, and a
    /// well-formed literal never has anything else after a closing quote.
    fn string(&mut self, quote: char) -> Result<String, LiteralError> {
        let start = self.pos;
        self.bump();
        let mut out = String::new();
        let quote_byte = u8::try_from(quote).expect("quotes are ASCII");
        loop {
            // Copy the plain run up to the next quote or backslash in one go: strings are most
            // of an answer, and hostile input may hold a very long one.
            let rest = self.rest();
            let Some(run) = rest.bytes().position(|b| b == quote_byte || b == b'\\') else {
                self.pos = start;
                return self.fail(format!("string not closed: expected {quote:?}"));
            };
            out.push_str(&rest[..run]);
            self.pos += run;
            match self.bump() {
                Some('\\') => self.escape(&mut out)?,
                _ if self.ends_string() => return Ok(out),
                _ => out.push(quote),
            }
        }
    }

    fn ends_string(&self) -> bool {
        self.rest()
            .trim_start()
            .chars()
            .next()
            .is_none_or(|c| matches!(c, ',' | ':' | '}' | ']' | ')'))
    }

    fn escape(&mut self, out: &mut String) -> Result<(), LiteralError> {
        let Some(c) = self.bump() else {
            return self.fail("string ends in a lone backslash");
        };
        match c {
            'n' => out.push('\n'),
            't' => out.push('\t'),
            'r' => out.push('\r'),
            'b' => out.push('\u{8}'),
            'f' => out.push('\u{c}'),
            '0' => out.push('\0'),
            '\\' | '\'' | '"' | '/' => out.push(c),
            'x' => {
                let code = self.hex(2)?;
                out.push(char::from_u32(code).expect("two hex digits are a valid char"));
            }
            'u' => {
                let code = self.hex(4)?;
                out.push(self.utf16(code)?);
            }
            other => {
                out.push('\\');
                out.push(other);
            }
        }
        Ok(())
    }

    /// A `\u` escape, joining a JSON surrogate pair (`\ud83d\ude00`) into one char.
    fn utf16(&mut self, high: u32) -> Result<char, LiteralError> {
        if let Some(c) = char::from_u32(high) {
            return Ok(c);
        }
        if (0xD800..0xDC00).contains(&high) && self.rest().starts_with("\\u") {
            self.pos += 2;
            let low = self.hex(4)?;
            if (0xDC00..0xE000).contains(&low) {
                let code = 0x10000 + ((high - 0xD800) << 10) + (low - 0xDC00);
                return Ok(char::from_u32(code).expect("a surrogate pair is a valid char"));
            }
        }
        self.fail(format!("\\u{high:04x} is a lone surrogate"))
    }

    fn hex(&mut self, digits: usize) -> Result<u32, LiteralError> {
        let rest = self.rest();
        match rest
            .get(..digits)
            .filter(|h| h.bytes().all(|b| b.is_ascii_hexdigit()))
        {
            Some(h) => {
                self.pos += digits;
                Ok(u32::from_str_radix(h, 16).expect("checked hex digits"))
            }
            None => self.fail(format!("expected {digits} hex digits after an escape")),
        }
    }

    /// A number: sign, digits, fraction, exponent; kept as text.
    fn number(&mut self) -> Result<Literal, LiteralError> {
        let start = self.pos;
        let bytes = self.text.as_bytes();
        let mut end = start;
        let digits = |from: usize| {
            bytes[from..]
                .iter()
                .take_while(|b| b.is_ascii_digit())
                .count()
        };
        if matches!(bytes.get(end), Some(b'-' | b'+')) {
            end += 1;
        }
        let whole = digits(end);
        end += whole;
        let mut fraction = 0;
        if bytes.get(end) == Some(&b'.') {
            fraction = digits(end + 1);
            end += 1 + fraction;
        }
        if whole + fraction == 0 {
            return self.fail("expected a number");
        }
        if matches!(bytes.get(end), Some(b'e' | b'E')) {
            let sign = usize::from(matches!(bytes.get(end + 1), Some(b'-' | b'+')));
            let exponent = digits(end + 1 + sign);
            if exponent > 0 {
                end += 1 + sign + exponent;
            }
        }
        self.pos = end;
        Ok(Literal::Num(self.text[start..end].to_string()))
    }

    /// A run of letters, digits and underscores (a bare key, a Python constant, a bare word).
    fn word(&mut self) -> &'a str {
        let start = self.pos;
        while self.peek().is_some_and(|c| c.is_alphanumeric() || c == '_') {
            self.bump();
        }
        &self.text[start..self.pos]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(text: &str) -> Literal {
        parse_prefix(text)
            .unwrap_or_else(|e| panic!("{text}: {e}"))
            .0
    }

    fn s(v: &str) -> Literal {
        Literal::Str(v.into())
    }

    fn n(v: &str) -> Literal {
        Literal::Num(v.into())
    }

    #[test]
    fn python_and_json_dicts_read_alike() {
        let expected = Literal::Dict(vec![
            ("action".into(), s("click")),
            ("value".into(), s("Apply")),
            ("position".into(), Literal::List(vec![n("0.3"), n("0.66")])),
        ]);
        for text in [
            r#"{"action": "click", "value": "Apply", "position": [0.3, 0.66]}"#,
            "{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66]}",
            "{'action': 'click', 'value': 'Apply', 'position': (0.3, 0.66),}",
            "{action: click, value: 'Apply', position: [0.3, 0.66,],}",
            "  {\n  'action' : 'click' ,\n 'value':'Apply','position':[ 0.3 ,0.66 ]\n}",
        ] {
            assert_eq!(read(text), expected, "{text}");
        }
    }

    #[test]
    fn python_constants_escapes_and_numbers() {
        let v = read(
            r#"{'a': True, 'b': False, 'c': None, 'd': null, 'e': 'it\'s \"x\"\n\u00e9\x41\q'}"#,
        );
        assert_eq!(v.get("a"), Some(&Literal::Bool(true)));
        assert_eq!(v.get("B"), Some(&Literal::Bool(false)));
        assert_eq!(v.get("c"), Some(&Literal::Null));
        assert_eq!(v.get("d"), Some(&Literal::Null));
        assert_eq!(v.get("e"), Some(&s("it's \"x\"\néA\\q")));
        assert_eq!(read(r#""\ud83d\ude00""#), s("😀"));
        assert_eq!(
            read("[-1, +2.5, .5, 6.6e-1, 3E2]"),
            Literal::List(vec![n("-1"), n("+2.5"), n(".5"), n("6.6e-1"), n("3E2")])
        );
    }

    #[test]
    fn unescaped_inner_quotes_are_text() {
        let v = read("{'value': 'Don't allow', 'b': \"Tap \"OK\" now\", 'c': 'users'', 'd': 1}");
        assert_eq!(v.get("value"), Some(&s("Don't allow")));
        assert_eq!(v.get("b"), Some(&s("Tap \"OK\" now")));
        assert_eq!(v.get("c"), Some(&s("users'")));
        assert_eq!(v.get("d"), Some(&n("1")));
    }

    #[test]
    fn stops_after_one_value() {
        let text = "{'a': 1}\n</Answer> and prose {";
        let (v, end) = parse_prefix(text).unwrap();
        assert_eq!(v, Literal::Dict(vec![("a".into(), n("1"))]));
        assert_eq!(&text[end..], "\n</Answer> and prose {");
    }

    #[test]
    fn malformed_literals_say_where() {
        let cases = [
            ("{'a': 1", "object not closed"),
            ("{a 1}", "expected ':'"),
            ("{'a': 1 'b': 2}", "expected ',' or '}'"),
            ("['x', 'y'", "list not closed"),
            ("{'a': 'unterminated}", "string not closed"),
            ("{'a': '\\u12'}", "hex digits"),
            ("{'a': '\\ud800'}", "lone surrogate"),
            ("{'a': -}", "expected a number"),
            ("", "end of the text"),
            ("@", "unexpected '@'"),
        ];
        for (text, needle) in cases {
            let err = parse_prefix(text).unwrap_err().to_string();
            assert!(err.contains(needle), "{text:?}: {err}");
        }
        let deep = "[".repeat(10_000);
        let err = parse_prefix(&deep).unwrap_err();
        assert!(err.reason.contains("nested deeper"), "{err}");
    }
}
