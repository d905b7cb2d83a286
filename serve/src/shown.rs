//! Error messages of a bounded size, whatever a client sent.
//!
//! Why: a refusal that echoes what the client sent (an unknown preset's name, a serde error
//! quoting an unknown field) grew with it: a 64 KiB preset name came back in `grpc-message`,
//! past what a client accepts in its response headers (grpc-go's default is 16 KiB), so the
//! client saw a protocol error instead of the refusal. [`bounded_message`] keeps every long
//! word (what an echoed value is) to its start and an ellipsis, and the whole message under a
//! limit, so the refusal still names the field and says what was wrong.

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
        if c.is_whitespace() {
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
        out.push(c);
        chars += 1;
    }
    out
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
}
