//! The Qwen2-VL chat template, the expansion of each image into its vision tokens, and the 3D
//! rotary positions (`get_rope_index`): text tokens advance all three sections together, an
//! image's tokens take (start, start + row, start + column), and text after an image resumes
//! one past the largest position used.

use std::path::Path;

use tokenizers::Tokenizer;

use super::config::Config;
use super::processor::PreparedImage;
use super::text::Positions;
use super::vision::Grid;
use super::ModelError;

const ENCODE: &str = "tokenize chat prompt";

/// The system prompt the template inserts when the chat has none.
pub const DEFAULT_SYSTEM: &str = "You are a helpful assistant.";
pub const IMAGE_PAD: &str = "<|image_pad|>";
/// The chat's special tokens, as the Qwen2 tokenizers define them.
pub const SPECIAL_TOKENS: &[&str] = &[
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
];

/// The published Qwen2-VL / Qwen2.5-VL template in Jinja, written beside checkpoints we create
/// so HF tools render chats as [`render`] does.
pub const CHAT_TEMPLATE_JINJA: &str = "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}";

/// One piece of a message.
#[derive(Clone, Debug, PartialEq)]
pub enum Content {
    Text(String),
    /// An image placeholder; the pixels travel separately, in order.
    Image,
}

/// A chat message.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    pub role: String,
    pub content: Vec<Content>,
}

impl Message {
    pub fn text(role: &str, text: &str) -> Message {
        Message {
            role: role.into(),
            content: vec![Content::Text(text.into())],
        }
    }
}

/// Renders `messages` as the published Qwen2-VL / Qwen2.5-VL template does (a default system
/// message when the first is not one; the assistant header when `add_generation_prompt`).
pub fn render(messages: &[Message], add_generation_prompt: bool) -> String {
    let mut s = String::new();
    for (i, m) in messages.iter().enumerate() {
        if i == 0 && m.role != "system" {
            s.push_str("<|im_start|>system\n");
            s.push_str(DEFAULT_SYSTEM);
            s.push_str("<|im_end|>\n");
        }
        s.push_str("<|im_start|>");
        s.push_str(&m.role);
        s.push('\n');
        for c in &m.content {
            match c {
                Content::Text(t) => s.push_str(t),
                Content::Image => {
                    s.push_str("<|vision_start|>");
                    s.push_str(IMAGE_PAD);
                    s.push_str("<|vision_end|>");
                }
            }
        }
        s.push_str("<|im_end|>\n");
    }
    if add_generation_prompt {
        s.push_str("<|im_start|>assistant\n");
    }
    s
}

/// Token ids of a rendered prompt, each `<|image_pad|>` expanded to its image's token count
/// (as the HF processor does before tokenizing).
pub fn encode(
    tokenizer: &Tokenizer,
    text: &str,
    images: &[PreparedImage],
    merge_size: usize,
) -> Result<Vec<u32>, ModelError> {
    let pads = text.matches(IMAGE_PAD).count();
    if pads != images.len() {
        return Err(ModelError::Input {
            op: ENCODE,
            detail: format!(
                "the prompt has {pads} image placeholders for {} images",
                images.len()
            ),
        });
    }
    let mut expanded = String::with_capacity(text.len());
    let mut rest = text;
    for img in images {
        let at = rest.find(IMAGE_PAD).expect("counted above");
        expanded.push_str(&rest[..at]);
        for _ in 0..img.tokens(merge_size) {
            expanded.push_str(IMAGE_PAD);
        }
        rest = &rest[at + IMAGE_PAD.len()..];
    }
    expanded.push_str(rest);
    let enc = tokenizer
        .encode(expanded.as_str(), true)
        .map_err(|e| ModelError::Tokenizer {
            op: ENCODE,
            path: Path::new("tokenizer.json").to_path_buf(),
            detail: e.to_string(),
        })?;
    Ok(enc.get_ids().to_vec())
}

/// The prompt's rotary positions and the next free position (where generation continues).
pub fn rope_positions(
    cfg: &Config,
    ids: &[u32],
    grids: &[Grid],
) -> Result<(Positions, u32), ModelError> {
    let m = cfg.vision.spatial_merge_size;
    let mut t = Vec::with_capacity(ids.len());
    let mut h = Vec::with_capacity(ids.len());
    let mut w = Vec::with_capacity(ids.len());
    let mut next: u32 = 0;
    let mut grids = grids.iter();
    let mut i = 0;
    while i < ids.len() {
        if ids[i] != cfg.image_token_id {
            t.push(next);
            h.push(next);
            w.push(next);
            next += 1;
            i += 1;
            continue;
        }
        let &[gt, gh, gw] = grids.next().ok_or_else(|| ModelError::Input {
            op: ENCODE,
            detail: "more image-token runs in the prompt than images".into(),
        })?;
        let (lh, lw) = (gh / m, gw / m);
        let n = gt * lh * lw;
        if ids.len() < i + n || ids[i..i + n].iter().any(|&id| id != cfg.image_token_id) {
            return Err(ModelError::Input {
                op: ENCODE,
                detail: format!(
                    "an image of grid {:?} needs {n} consecutive image tokens at {i}",
                    [gt, gh, gw]
                ),
            });
        }
        let mut top = next;
        for ft in 0..gt {
            for y in 0..lh {
                for x in 0..lw {
                    let (pt, py, px) = (next + ft as u32, next + y as u32, next + x as u32);
                    t.push(pt);
                    h.push(py);
                    w.push(px);
                    top = top.max(pt).max(py).max(px);
                }
            }
        }
        next = top + 1;
        i += n;
    }
    if grids.next().is_some() {
        return Err(ModelError::Input {
            op: ENCODE,
            detail: "more images than image-token runs in the prompt".into(),
        });
    }
    Ok((Positions([t, h, w]), next))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_jinja_template_is_the_fixtures() {
        let saved = include_str!("../../../tests/fixtures/qwen25vl-tiny/model/chat_template.jinja");
        assert_eq!(saved, CHAT_TEMPLATE_JINJA);
    }

    #[test]
    fn render_adds_the_default_system_prompt_and_vision_tokens() {
        let msgs = [Message {
            role: "user".into(),
            content: vec![Content::Image, Content::Text("Hi".into())],
        }];
        assert_eq!(
            render(&msgs, true),
            "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n\
             <|vision_start|><|image_pad|><|vision_end|>Hi<|im_end|>\n<|im_start|>assistant\n"
        );
    }

    #[test]
    fn image_positions_take_rows_for_height_and_columns_for_width() {
        // HF get_rope_index on [text, text, image of merged 3x5, text]: the image's tokens run
        // row by row at (2, 2 + row, 2 + column); the text after it resumes at 2 + max(3, 5).
        let cfg = Config::from_json_str(
            include_str!("../../../tests/fixtures/qwen25vl-tiny/model/config.json"),
            Path::new("config.json"),
        )
        .unwrap();
        let img = cfg.image_token_id;
        let mut ids = vec![1, 2];
        ids.extend(std::iter::repeat_n(img, 15));
        ids.push(3);
        let (Positions([t, h, w]), next) = rope_positions(&cfg, &ids, &[[1, 6, 10]]).unwrap();
        assert_eq!(t, [vec![0, 1], vec![2; 15], vec![7]].concat());
        let rows: Vec<u32> = (0..3).flat_map(|y| [2 + y; 5]).collect();
        let cols: Vec<u32> = (0..3).flat_map(|_| 2..7).collect();
        assert_eq!(h, [vec![0, 1], rows, vec![7]].concat());
        assert_eq!(w, [vec![0, 1], cols, vec![7]].concat());
        assert_eq!(next, 8);
    }
}
