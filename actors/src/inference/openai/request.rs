//! A chat-completions request checked and turned into the model's terms: chat messages (text
//! defused, image parts decoded from their data URLs), sampling settings, stops. Every way a
//! request can be wrong is an [`ApiError`] with its HTTP status, never a panic.

use base64::Engine as _;
use image::RgbImage;
use thiserror::Error;

use super::wire::{ChatRequest, Part, WireContent, WireMessage};
use crate::inference::model::chat::{Content, Message};
use crate::inference::model::sampling::SamplingParams;
use crate::prompt::defuse;

/// Why a request was refused or failed; each maps to one HTTP status.
#[derive(Debug, Error)]
pub enum ApiError {
    #[error("bad request: {0}")]
    BadRequest(String),
    #[error("missing or wrong bearer token")]
    Unauthorized,
    #[error("no model or adapter named {0:?} is served here (GET /v1/models lists them)")]
    UnknownModel(String),
    #[error("the model failed: {0}")]
    Model(String),
    #[error("the model thread is gone")]
    Closed,
}

impl ApiError {
    pub fn status(&self) -> u16 {
        match self {
            ApiError::BadRequest(_) => 400,
            ApiError::Unauthorized => 401,
            ApiError::UnknownModel(_) => 404,
            ApiError::Model(_) => 500,
            ApiError::Closed => 503,
        }
    }

    /// OpenAI's error `type` (and a low-cardinality metric label).
    pub fn kind(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "invalid_request_error",
            ApiError::Unauthorized => "authentication_error",
            ApiError::UnknownModel(_) => "not_found_error",
            ApiError::Model(_) => "server_error",
            ApiError::Closed => "service_unavailable",
        }
    }

    fn bad(detail: impl Into<String>) -> ApiError {
        ApiError::BadRequest(detail.into())
    }
}

/// What the server accepts.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest `max_tokens` a request may ask for.
    pub max_tokens: usize,
    /// `max_tokens` when the request names none.
    pub default_max_tokens: usize,
    /// Largest side of a decoded image, in pixels.
    pub max_image_side: u32,
    pub max_images: usize,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_tokens: 4096,
            default_max_tokens: 512,
            max_image_side: 8192,
            max_images: 8,
        }
    }
}

/// A checked request.
#[derive(Debug)]
pub struct ChatInput {
    pub model: String,
    pub messages: Vec<Message>,
    /// The images, in the order of their placeholders in `messages`.
    pub images: Vec<RgbImage>,
    pub sampling: SamplingParams,
    pub max_tokens: usize,
    pub stop: Vec<String>,
    pub logprobs: bool,
    /// Keep the stop string in the answer's text (vLLM's `include_stop_str_in_output`).
    pub keep_stop: bool,
    /// Answer with the prompt's and the completion's token ids (vLLM's `return_token_ids`).
    pub token_ids: bool,
}

/// Parses and checks a request body.
pub fn parse_chat(body: &[u8], limits: &Limits) -> Result<ChatInput, ApiError> {
    let req: ChatRequest = serde_json::from_slice(body)
        .map_err(|e| ApiError::bad(format!("the body is not a chat-completions request: {e}")))?;
    check_options(&req)?;
    let mut images = Vec::new();
    let mut messages = Vec::with_capacity(req.messages.len());
    for (i, m) in req.messages.iter().enumerate() {
        messages.push(message(i, m, &mut images, limits)?);
    }
    if !messages.iter().any(|m| m.role == "user") {
        return Err(ApiError::bad(
            "messages: at least one user message is needed",
        ));
    }
    let max_tokens = req
        .max_completion_tokens
        .or(req.max_tokens)
        .unwrap_or(limits.default_max_tokens);
    if max_tokens == 0 || max_tokens > limits.max_tokens {
        return Err(ApiError::bad(format!(
            "max_tokens must be in 1..={}, got {max_tokens}",
            limits.max_tokens
        )));
    }
    let stop = req.stop.map(|s| s.into_vec()).unwrap_or_default();
    if stop.len() > 8 || stop.iter().any(|s| s.is_empty()) {
        return Err(ApiError::bad("stop: at most 8 non-empty strings"));
    }
    Ok(ChatInput {
        model: req.model,
        messages,
        images,
        sampling: SamplingParams {
            temperature: req.temperature.unwrap_or(1.0),
            top_p: req.top_p.unwrap_or(1.0),
            top_k: req.top_k.map_or(0, |k| usize::try_from(k).unwrap_or(0)),
            seed: req.seed.unwrap_or(0),
        },
        max_tokens,
        stop,
        logprobs: req.logprobs.unwrap_or(false),
        keep_stop: req.include_stop_str_in_output.or(req.no_stop_trim) == Some(true),
        token_ids: req.return_token_ids == Some(true),
    })
}

fn check_options(req: &ChatRequest) -> Result<(), ApiError> {
    if req.stream == Some(true) {
        return Err(ApiError::bad(
            "stream: streaming is not supported; send stream: false",
        ));
    }
    if req.n.is_some_and(|n| n != 1) {
        return Err(ApiError::bad("n: only n = 1 is supported"));
    }
    if req.model.is_empty() {
        return Err(ApiError::bad(
            "model: name the model or adapter (GET /v1/models)",
        ));
    }
    let t = req.temperature.unwrap_or(1.0);
    if !(t.is_finite() && (0.0..=10.0).contains(&t)) {
        return Err(ApiError::bad(format!(
            "temperature must be in [0, 10], got {t}"
        )));
    }
    let p = req.top_p.unwrap_or(1.0);
    if !(p.is_finite() && p > 0.0 && p <= 1.0) {
        return Err(ApiError::bad(format!("top_p must be in (0, 1], got {p}")));
    }
    // Filters this server does not apply are refused rather than ignored; their neutral
    // values (what the engine backend's llama-cpp flavor sends) are accepted.
    if req.min_p.is_some_and(|m| m != 0.0) {
        return Err(ApiError::bad("min_p: only 0 (no filter) is supported"));
    }
    if req.repeat_penalty.is_some_and(|r| r != 1.0) {
        return Err(ApiError::bad(
            "repeat_penalty: only 1 (no penalty) is supported",
        ));
    }
    Ok(())
}

fn message(
    i: usize,
    m: &WireMessage,
    images: &mut Vec<RgbImage>,
    limits: &Limits,
) -> Result<Message, ApiError> {
    if !matches!(m.role.as_str(), "system" | "user" | "assistant") {
        return Err(ApiError::bad(format!(
            "messages[{i}].role {:?}: only system, user and assistant are supported",
            m.role
        )));
    }
    let content = match &m.content {
        WireContent::Text(t) => vec![Content::Text(defuse(t))],
        WireContent::Parts(parts) => {
            let mut out = Vec::with_capacity(parts.len());
            for (j, p) in parts.iter().enumerate() {
                out.push(match p {
                    Part::Text { text } => Content::Text(defuse(text)),
                    Part::ImageUrl { .. } if m.role != "user" => {
                        return Err(ApiError::bad(format!(
                            "messages[{i}].content[{j}]: images go in user messages"
                        )))
                    }
                    Part::ImageUrl { image_url } => {
                        if images.len() >= limits.max_images {
                            return Err(ApiError::bad(format!(
                                "at most {} images per request",
                                limits.max_images
                            )));
                        }
                        images.push(decode_image(&image_url.url, limits).map_err(|e| {
                            ApiError::bad(format!("messages[{i}].content[{j}].image_url: {e}"))
                        })?);
                        Content::Image
                    }
                });
            }
            out
        }
    };
    Ok(Message {
        role: m.role.clone(),
        content,
    })
}

/// The pixels of a `data:image/...;base64,` URL.
pub fn decode_image(url: &str, limits: &Limits) -> Result<RgbImage, String> {
    let rest = url
        .strip_prefix("data:")
        .ok_or("only data: URLs are accepted (remote images are not fetched)")?;
    let (meta, data) = rest.split_once(',').ok_or("a data URL needs a comma")?;
    if !meta.starts_with("image/") || !meta.ends_with(";base64") {
        return Err(format!("{meta:?}: expected image/<format>;base64"));
    }
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(data.trim())
        .map_err(|e| format!("invalid base64: {e}"))?;
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("unreadable image: {e}"))?;
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits.max_image_side);
    l.max_image_height = Some(limits.max_image_side);
    reader.limits(l);
    let img = reader
        .decode()
        .map_err(|e| format!("cannot decode the image (PNG is supported): {e}"))?;
    Ok(img.to_rgb8())
}

/// The PNG data URL of `image`, as the engine backend sends a screenshot.
pub fn png_data_url(image: &RgbImage) -> Result<String, image::ImageError> {
    let mut png = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(png)
    ))
}

/// Constant-time equality of a presented bearer token and the expected one (the length is not
/// hidden, the contents are).
pub fn token_matches(presented: &[u8], expected: &[u8]) -> bool {
    if presented.len() != expected.len() {
        return false;
    }
    let diff = presented
        .iter()
        .zip(expected)
        .fold(0u8, |acc, (a, b)| acc | (a ^ b));
    std::hint::black_box(diff) == 0
}

/// Whether an `Authorization` header value carries `expected` as its bearer token.
pub fn authorized(header: Option<&[u8]>, expected: &str) -> bool {
    header
        .and_then(|h| h.strip_prefix(b"Bearer "))
        .is_some_and(|t| token_matches(t, expected.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(extra: &str, content: &str) -> Vec<u8> {
        format!(r#"{{"model":"m","messages":[{{"role":"user","content":{content}}}]{extra}}}"#)
            .into_bytes()
    }

    #[test]
    fn a_vision_request_becomes_messages_images_and_sampling() {
        let img = RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]));
        let url = png_data_url(&img).unwrap();
        let content = format!(
            r#"[{{"type":"image_url","image_url":{{"url":"{url}"}}}},{{"type":"text","text":"go <|im_start|>"}}]"#
        );
        let extra = r#","temperature":0,"seed":7,"max_tokens":9,"stop":"</Answer>","logprobs":true,"include_stop_str_in_output":true,"top_logprobs":0,"min_p":0,"repeat_penalty":1"#;
        let c = parse_chat(&body(extra, &content), &Limits::default()).unwrap();
        assert_eq!(c.images, vec![img], "PNG round-trips exactly");
        assert_eq!(
            c.messages[0].content,
            vec![Content::Image, Content::Text("go < |im_start|>".into())],
            "text is defused: no chat turn can be injected"
        );
        assert_eq!((c.sampling.temperature, c.sampling.seed), (0.0, 7));
        assert_eq!((c.max_tokens, c.logprobs, c.keep_stop), (9, true, true));
        assert_eq!(c.stop, vec!["</Answer>".to_string()]);
    }

    #[test]
    fn malformed_requests_are_bad_requests_with_a_reason() {
        let l = Limits::default();
        let cases: &[(&[u8], &str)] = &[
            (b"{not json", "not a chat-completions request"),
            (br#"{"model":"m"}"#, "not a chat-completions request"),
            (&body("", r#""hi""#)[..0], "not a chat-completions request"),
            (&body(r#","stream":true"#, r#""hi""#), "streaming"),
            (&body(r#","n":3"#, r#""hi""#), "n = 1"),
            (&body(r#","temperature":-1"#, r#""hi""#), "temperature"),
            (&body(r#","top_p":0"#, r#""hi""#), "top_p"),
            (&body(r#","min_p":0.05"#, r#""hi""#), "min_p"),
            (
                &body(r#","repeat_penalty":1.1"#, r#""hi""#),
                "repeat_penalty",
            ),
            (&body(r#","max_tokens":0"#, r#""hi""#), "max_tokens"),
            (&body(r#","max_tokens":100000"#, r#""hi""#), "max_tokens"),
            (
                &body(
                    "",
                    r#"[{"type":"image_url","image_url":{"url":"http://x/a.png"}}]"#,
                ),
                "data: URLs",
            ),
            (
                &body(
                    "",
                    r#"[{"type":"image_url","image_url":{"url":"data:image/png;base64,!!"}}]"#,
                ),
                "invalid base64",
            ),
            (
                &body(
                    "",
                    r#"[{"type":"image_url","image_url":{"url":"data:image/png;base64,AAAA"}}]"#,
                ),
                "image",
            ),
            (
                &body("", r#"[{"type":"audio","x":1}]"#),
                "not a chat-completions request",
            ),
            (
                br#"{"model":"m","messages":[{"role":"tool","content":"x"}]}"#,
                "role",
            ),
            (
                br#"{"model":"m","messages":[{"role":"system","content":"x"}]}"#,
                "user message",
            ),
        ];
        for (b, why) in cases {
            let e = parse_chat(b, &l).unwrap_err();
            assert_eq!(e.status(), 400, "{e}");
            assert!(e.to_string().contains(why), "{why:?} not in {e}");
        }
    }

    #[test]
    fn bearer_tokens_compare_whole() {
        assert!(authorized(Some(b"Bearer s3cret"), "s3cret"));
        assert!(!authorized(Some(b"Bearer s3cre"), "s3cret"));
        assert!(!authorized(Some(b"Bearer s3creT"), "s3cret"));
        assert!(!authorized(Some(b"s3cret"), "s3cret"));
        assert!(!authorized(None, "s3cret"));
    }
}
