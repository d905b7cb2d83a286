//! Error messages of a bounded size, whatever a client sent.
//!
//! Why: a refusal that echoes what the client sent (an unknown preset's name, a serde error
//! quoting an unknown field) grew with it: a 64 KiB preset name came back in `grpc-message`,
//! past what a client accepts in its response headers (grpc-go's default is 16 KiB), so the
//! client saw a protocol error instead of the refusal. [`bounded_message`] keeps every long
//! word (what an echoed value is) to its start and an ellipsis, and the whole message under a
//! limit, so the refusal still names the field and says what was wrong.
//!
//! It also shows control characters (NUL, ESC, newlines) and the invisible ones that change
//! how text around them reads (zero-width characters, bidirectional overrides) as Rust escapes
//! (`\u{1b}`): an echoed name with an ESC sequence in it recoloured or rewrote the terminal
//! that printed the refusal, and a NUL cut it short in C clients.

/// Longest word (run of non-whitespace) kept whole, in characters.
pub const MAX_SHOWN_WORD_CHARS: usize = 120;
/// Longest message kept whole, in characters.
pub const MAX_MESSAGE_CHARS: usize = 1024;

const ELLIPSIS: &str = "…";

/// `message` with each word longer than [`MAX_SHOWN_WORD_CHARS`] cut to that many characters
/// and an ellipsis, and the result cut to [`MAX_MESSAGE_CHARS`] the same way.
pub fn bounded_message(message: &str) -> String {
    let mut out = String::with_capacity(message.len().min(4 * MAX_MESSAGE_CHARS));
    let mut word = 0usize;
    let mut chars = 0usize;
    for c in message.chars() {
        if chars >= MAX_MESSAGE_CHARS {
            out.push_str(ELLIPSIS);
            return out;
        }
        let hidden = is_hidden(c);
        // A hidden character is escaped and counts as part of the word it is in, even a newline.
        if c.is_whitespace() && !hidden {
            word = 0;
        } else {
            word += 1;
            if word > MAX_SHOWN_WORD_CHARS {
                if word == MAX_SHOWN_WORD_CHARS + 1 {
                    out.push_str(ELLIPSIS);
                    chars += 1;
                }
                continue;
            }
        }
        if hidden {
            for e in c.escape_unicode() {
                out.push(e);
                chars += 1;
            }
        } else {
            out.push(c);
            chars += 1;
        }
    }
    out
}

/// Characters a message shows escaped: controls, and the invisible ones that change how the
/// text around them reads (zero-width spaces and joiners, bidirectional marks, embeddings,
/// overrides and isolates, the byte-order mark).
pub fn is_hidden(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2060}'..='\u{2069}' | '\u{FEFF}')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_echoed_values_are_cut_with_an_ellipsis_and_the_rest_is_kept() {
        let name = "x".repeat(64 * 1024);
        let got = bounded_message(&format!("preset: unknown job preset `{name}` (known: quick, paper)"));
        assert!(got.starts_with("preset: unknown job preset `xxx"), "{got}");
        assert!(got.ends_with("… (known: quick, paper)"), "{got}");
        assert!(got.chars().count() < 200, "{}", got.len());
        // Short messages and short words are left as they are, multi-byte characters too.
        let plain = "table1_presets[0].torso_scale: 1e-300 is too small (the range is 0.1 to 4) — 実験";
        assert_eq!(bounded_message(plain), plain);
        // Many short words: the whole is bounded.
        let long = "a ".repeat(10_000);
        let got = bounded_message(&long);
        assert_eq!(got.chars().count(), MAX_MESSAGE_CHARS + 1);
        assert!(got.ends_with(ELLIPSIS));
    }

    /// An echoed name with NUL and an ESC sequence came back as it was, and a terminal that
    /// printed the refusal took the sequence as a command.
    #[test]
    fn control_and_invisible_characters_are_shown_escaped() {
        let got = bounded_message("preset: unknown job preset `a\0b\x1b[31mred\u{202E}cba` (known: quick)");
        assert_eq!(got, "preset: unknown job preset `a\\u{0}b\\u{1b}[31mred\\u{202e}cba` (known: quick)");
        assert!(!got.chars().any(is_hidden), "{got:?}");
        // A long run of them is cut like any long word.
        let got = bounded_message(&"\0".repeat(10_000));
        assert!(got.chars().count() <= MAX_SHOWN_WORD_CHARS * 6 + 1, "{}", got.len());
        assert!(got.ends_with(ELLIPSIS));
    }
}
