//! The device shell, as far as `adb shell` command lines need it: the quoting, separators and
//! substitutions of a POSIX shell (Android's mksh), so that a command line that would run more
//! than one command on a phone runs more than one here too. That is what makes the escaping
//! tests meaningful: an unescaped `; reboot` or `$(id)` in typed text really executes on the
//! simulated device (and shows up in its command log) exactly as it would on a real one.
//!
//! Supported: `'…'`, `"…"` (with `\` escapes and substitutions inside), `\x`, `$(…)`, `` `…` ``,
//! `$?`, other `$NAME` (empty), separators `;` `&&` `||` `|` `&` and newlines, `# comments`,
//! and `> FILE` / `2>&1` redirections (stdout and stderr are one stream in shell v1).

/// One piece of a word before expansion.
#[derive(Clone, Debug, PartialEq)]
enum Part {
    Lit(String),
    /// A command substitution: the inner command line.
    Subst(String),
    /// `$?`.
    Status,
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Word(Vec<Part>),
    /// `;`, `&&`, `||`, `|`, `&`, `>`, `<`, `2>&1`.
    Op(&'static str),
}

/// Why a command line could not be parsed (what mksh reports as a syntax error).
#[derive(Clone, Debug, PartialEq)]
pub struct SyntaxError(pub String);

fn tokenize(line: &str) -> Result<Vec<Tok>, SyntaxError> {
    let chars: Vec<char> = line.chars().collect();
    let mut toks = Vec::new();
    let mut word: Vec<Part> = Vec::new();
    let mut in_word = false;
    let mut i = 0;
    let push_lit = |word: &mut Vec<Part>, c: char| match word.last_mut() {
        Some(Part::Lit(s)) => s.push(c),
        _ => word.push(Part::Lit(c.to_string())),
    };
    macro_rules! end_word {
        () => {
            if in_word {
                toks.push(Tok::Word(std::mem::take(&mut word)));
                in_word = false;
            }
        };
    }
    while i < chars.len() {
        let c = chars[i];
        match c {
            ' ' | '\t' => {
                end_word!();
                i += 1;
            }
            '\n' | ';' => {
                end_word!();
                toks.push(Tok::Op(";"));
                i += 1;
            }
            '#' if !in_word => {
                while i < chars.len() && chars[i] != '\n' {
                    i += 1;
                }
            }
            '&' | '|' => {
                end_word!();
                let double = chars.get(i + 1) == Some(&c);
                toks.push(Tok::Op(match (c, double) {
                    ('&', true) => "&&",
                    ('&', false) => "&",
                    ('|', true) => "||",
                    _ => "|",
                }));
                i += if double { 2 } else { 1 };
            }
            '>' | '<' => {
                let dup_stderr = word == [Part::Lit("2".into())]
                    && chars.get(i + 1) == Some(&'&')
                    && chars.get(i + 2) == Some(&'1');
                if dup_stderr {
                    word.clear();
                    in_word = false;
                    toks.push(Tok::Op("2>&1"));
                    i += 3;
                } else {
                    end_word!();
                    toks.push(Tok::Op(if c == '>' { ">" } else { "<" }));
                    i += 1;
                }
            }
            '\'' => {
                in_word = true;
                let end = chars[i + 1..]
                    .iter()
                    .position(|&c| c == '\'')
                    .ok_or_else(|| SyntaxError("unterminated ' string".into()))?;
                let s: String = chars[i + 1..i + 1 + end].iter().collect();
                match word.last_mut() {
                    Some(Part::Lit(l)) => l.push_str(&s),
                    _ => word.push(Part::Lit(s)),
                }
                i += end + 2;
            }
            '"' => {
                in_word = true;
                i += 1;
                // An empty "" still makes a word.
                if !matches!(word.last(), Some(Part::Lit(_))) {
                    word.push(Part::Lit(String::new()));
                }
                loop {
                    let Some(&d) = chars.get(i) else {
                        return Err(SyntaxError("unterminated \" string".into()));
                    };
                    match d {
                        '"' => {
                            i += 1;
                            break;
                        }
                        '\\' if matches!(chars.get(i + 1), Some('$' | '`' | '"' | '\\' | '\n')) => {
                            if chars[i + 1] != '\n' {
                                push_lit(&mut word, chars[i + 1]);
                            }
                            i += 2;
                        }
                        '$' | '`' => i = dollar_or_backtick(&chars, i, &mut word)?,
                        _ => {
                            push_lit(&mut word, d);
                            i += 1;
                        }
                    }
                }
            }
            '\\' => {
                in_word = true;
                match chars.get(i + 1) {
                    Some('\n') => {}
                    Some(&n) => push_lit(&mut word, n),
                    None => {}
                }
                i += 2;
            }
            '$' | '`' => {
                in_word = true;
                i = dollar_or_backtick(&chars, i, &mut word)?;
            }
            _ => {
                in_word = true;
                push_lit(&mut word, c);
                i += 1;
            }
        }
    }
    if in_word {
        toks.push(Tok::Word(word));
    }
    Ok(toks)
}

/// Parses `$(…)`, `` `…` ``, `$?` or `$NAME` at `i`; returns the index after it.
fn dollar_or_backtick(
    chars: &[char],
    i: usize,
    word: &mut Vec<Part>,
) -> Result<usize, SyntaxError> {
    if chars[i] == '`' {
        let end = chars[i + 1..]
            .iter()
            .position(|&c| c == '`')
            .ok_or_else(|| SyntaxError("unterminated ` substitution".into()))?;
        word.push(Part::Subst(chars[i + 1..i + 1 + end].iter().collect()));
        return Ok(i + end + 2);
    }
    match chars.get(i + 1) {
        Some('(') => {
            let mut depth = 1;
            let mut j = i + 2;
            let mut quote: Option<char> = None;
            while j < chars.len() {
                let c = chars[j];
                match (quote, c) {
                    (Some(q), c) if c == q => quote = None,
                    (Some(_), _) => {}
                    (None, '\'' | '"') => quote = Some(c),
                    (None, '(') => depth += 1,
                    (None, ')') => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    _ => {}
                }
                j += 1;
            }
            if depth != 0 {
                return Err(SyntaxError("unterminated $( substitution".into()));
            }
            word.push(Part::Subst(chars[i + 2..j].iter().collect()));
            Ok(j + 1)
        }
        Some('?') => {
            word.push(Part::Status);
            Ok(i + 2)
        }
        Some(c) if c.is_ascii_alphabetic() || *c == '_' || *c == '{' => {
            // Variables are unset on this device: they expand to nothing.
            let mut j = i + 1;
            if chars[j] == '{' {
                while j < chars.len() && chars[j] != '}' {
                    j += 1;
                }
                return Ok(j + 1);
            }
            while j < chars.len() && (chars[j].is_ascii_alphanumeric() || chars[j] == '_') {
                j += 1;
            }
            Ok(j)
        }
        _ => {
            match word.last_mut() {
                Some(Part::Lit(s)) => s.push('$'),
                _ => word.push(Part::Lit("$".into())),
            }
            Ok(i + 1)
        }
    }
}

/// What runs one simple command (argv\[0\] and its arguments).
pub trait Exec {
    /// Runs `argv` with `stdin`; returns its output (stdout and stderr interleaved, as shell
    /// v1 delivers them) and exit status.
    fn exec(&mut self, argv: &[String], stdin: &[u8]) -> (Vec<u8>, i32);

    /// Writes a file (for `> FILE`); an error text if the path cannot be written.
    fn write_file(&mut self, path: &str, data: &[u8]) -> Result<(), String>;
}

/// Runs a command line as mksh would: returns the output and the last exit status.
pub fn run(line: &str, x: &mut dyn Exec) -> (Vec<u8>, i32) {
    run_with_status(line, x, 0)
}

fn run_with_status(line: &str, x: &mut dyn Exec, mut status: i32) -> (Vec<u8>, i32) {
    let toks = match tokenize(line) {
        Ok(t) => t,
        Err(SyntaxError(e)) => {
            return (
                format!("/system/bin/sh: syntax error: {e}\n").into_bytes(),
                1,
            );
        }
    };
    let mut out = Vec::new();
    let mut pipe_in: Option<Vec<u8>> = None;
    let mut skip = false;
    let mut argv: Vec<String> = Vec::new();
    let mut redirect: Option<String> = None;
    let mut iter = toks.into_iter().peekable();
    loop {
        let tok = iter.next();
        match tok {
            Some(Tok::Word(parts)) => {
                if skip {
                    continue;
                }
                let mut w = String::new();
                for p in parts {
                    match p {
                        Part::Lit(s) => w.push_str(&s),
                        Part::Status => w.push_str(&status.to_string()),
                        Part::Subst(inner) => {
                            let (o, st) = run_with_status(&inner, x, status);
                            status = st;
                            let s = String::from_utf8_lossy(&o);
                            w.push_str(s.trim_end_matches('\n'));
                        }
                    }
                }
                argv.push(w);
            }
            Some(Tok::Op(">")) => {
                if let Some(Tok::Word(parts)) = iter.next() {
                    let target: String = parts
                        .into_iter()
                        .map(|p| match p {
                            Part::Lit(s) => s,
                            _ => String::new(),
                        })
                        .collect();
                    redirect = Some(target);
                } else {
                    return (
                        b"/system/bin/sh: syntax error: > without a file\n".to_vec(),
                        1,
                    );
                }
            }
            Some(Tok::Op("<")) => {
                let _ = iter.next();
            }
            Some(Tok::Op("2>&1")) => {}
            other => {
                // End of a simple command: run it (unless an && / || skipped it).
                if !skip && !argv.is_empty() {
                    let stdin = pipe_in.take().unwrap_or_default();
                    let (o, st) = x.exec(&argv, &stdin);
                    status = st;
                    match (&redirect, &other) {
                        (Some(path), _) => {
                            if let Err(e) = x.write_file(path, &o) {
                                out.extend_from_slice(format!("/system/bin/sh: {e}\n").as_bytes());
                                status = 1;
                            }
                        }
                        (None, Some(Tok::Op("|"))) => pipe_in = Some(o),
                        (None, _) => out.extend_from_slice(&o),
                    }
                }
                argv.clear();
                redirect = None;
                skip = match other {
                    Some(Tok::Op("&&")) => status != 0 || skip,
                    Some(Tok::Op("||")) => status == 0 && !skip,
                    _ => false,
                };
                if other.is_none() {
                    break;
                }
            }
        }
    }
    (out, status)
}

/// Splits a command line into words without running anything (for tests and logs); `None`
/// if the line holds more than one command or any substitution.
pub fn plain_words(line: &str) -> Option<Vec<String>> {
    let toks = tokenize(line).ok()?;
    toks.into_iter()
        .map(|t| match t {
            Tok::Word(parts) => parts
                .into_iter()
                .map(|p| match p {
                    Part::Lit(s) => Some(s),
                    _ => None,
                })
                .collect::<Option<String>>(),
            Tok::Op(_) => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records every command it is asked to run; `echo` echoes, `false` fails.
    #[derive(Default)]
    struct Log(Vec<Vec<String>>);

    impl Exec for Log {
        fn exec(&mut self, argv: &[String], _stdin: &[u8]) -> (Vec<u8>, i32) {
            self.0.push(argv.to_vec());
            match argv[0].as_str() {
                "echo" => (format!("{}\n", argv[1..].join(" ")).into_bytes(), 0),
                "false" => (Vec::new(), 1),
                _ => (Vec::new(), 0),
            }
        }
        fn write_file(&mut self, _: &str, _: &[u8]) -> Result<(), String> {
            Ok(())
        }
    }

    fn commands(line: &str) -> Vec<Vec<String>> {
        let mut log = Log::default();
        run(line, &mut log);
        log.0
    }

    #[test]
    fn separators_and_substitutions_execute_like_a_shell() {
        assert_eq!(commands("a; b && c || d").len(), 3);
        assert_eq!(commands("false && b; c").len(), 2);
        assert_eq!(
            commands("echo $(id)"),
            [vec!["id".to_string()], vec!["echo".into(), "".into()]]
        );
        assert_eq!(commands("echo `id`").len(), 2);
        assert_eq!(commands("echo \"$(id)\"").len(), 2);
        assert_eq!(commands("a\nb").len(), 2);
    }

    #[test]
    fn quotes_keep_text_literal() {
        let c = commands(r#"input text 'a; b $(c) `d` "e"' "f\$g" h\;i"#);
        assert_eq!(
            c,
            [vec![
                "input".to_string(),
                "text".into(),
                r#"a; b $(c) `d` "e""#.into(),
                "f$g".into(),
                "h;i".into()
            ]]
        );
        assert_eq!(commands("echo 'it'\\''s'")[0][1], "it's");
        let mut log = Log::default();
        assert_eq!(run("false; echo $?", &mut log).0, b"1\n");
        assert!(String::from_utf8(run("echo 'open", &mut log).0)
            .unwrap()
            .contains("syntax error"));
        assert_eq!(
            plain_words("input tap 1 2").unwrap(),
            ["input", "tap", "1", "2"]
        );
        assert_eq!(plain_words("a; b"), None);
    }
}
