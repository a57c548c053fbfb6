//! The model's input of a step: the SE-GA template rendered, chat-templated for Qwen2.5-VL,
//! tokenized, with the screenshot preprocessed. Plain logic over the model room, so the
//! rollout's prompter (`inference::model_policy`) and the learner's policy both build prompts
//! through it without importing each other.

use candle_core::Device;
use image::{buffer::ConvertBuffer, RgbImage, RgbaImage};
use tokenizers::Tokenizer;

use super::chat::{self, Content, Message};
use super::processor::{ImageProcessor, PreparedImage};
use super::vlm::Prompt;
use super::ModelError;
use crate::prompt::{self, PromptContext, PromptTemplate};

/// Renders a context into the model's input: the SE-GA template, chat-templated for
/// Qwen2.5-VL, with the screenshot in the user turn. The rollout's `Prompter` and the
/// learner's policy both encode through it, so the learner scores and samples exactly the
/// prompt a worker acted on.
#[derive(Clone)]
pub struct PromptEncoder {
    tokenizer: Tokenizer,
    processor: ImageProcessor,
    merge_size: usize,
    pub template: PromptTemplate,
    /// Attach the screenshot when there is one (`--no-image` turns it off).
    pub image: bool,
    /// Where the preprocessed pixels go: the model's device.
    device: Device,
}

const PROMPT: &str = "build a model prompt";

/// The chat of one step: the template's system turn, and its user turn with the screenshot's
/// placeholder first when `image`. The in-process encoder renders exactly these, and the engine
/// backend sends them as OpenAI messages, so both feed the model the same prompt.
pub fn step_messages(template: &PromptTemplate, ctx: &PromptContext, image: bool) -> Vec<Message> {
    let p = template.render(ctx);
    let mut user = Vec::with_capacity(2);
    if image {
        user.push(Content::Image);
    }
    user.push(Content::Text(p.user));
    vec![
        Message::text("system", &p.system),
        Message {
            role: "user".into(),
            content: user,
        },
    ]
}

impl PromptEncoder {
    pub fn new(
        tokenizer: Tokenizer,
        processor: ImageProcessor,
        merge_size: usize,
        template: PromptTemplate,
        image: bool,
    ) -> PromptEncoder {
        PromptEncoder {
            tokenizer,
            processor,
            merge_size,
            template,
            image,
            device: Device::Cpu,
        }
    }

    /// The encoder of the checkpoint in `dir` (its `config.json`, `tokenizer.json` and image
    /// processor; no weights), on the CPU: what an engine serving that checkpoint should
    /// tokenize a prompt into.
    pub fn from_dir(
        dir: &std::path::Path,
        template: PromptTemplate,
        image: bool,
    ) -> Result<PromptEncoder, ModelError> {
        let config = super::config::Config::from_file(&dir.join("config.json"))?;
        let tokenizer = super::weights::load_tokenizer(&dir.join("tokenizer.json"))?;
        let processor = ImageProcessor::from_dir(dir)?;
        Ok(PromptEncoder::new(
            tokenizer,
            processor,
            config.vision.spatial_merge_size,
            template,
            image,
        ))
    }

    /// The same encoder, preparing images on `device` (the model's).
    pub fn on(mut self, device: Device) -> PromptEncoder {
        self.device = device;
        self
    }

    /// The prompt of `ctx`, the screenshot attached when the encoder takes images and there is
    /// one (a context recorded without screenshots is text-only).
    pub fn encode(
        &self,
        ctx: &PromptContext,
        screenshot: Option<&RgbaImage>,
    ) -> Result<Prompt, ModelError> {
        let mut images = Vec::new();
        let shot = screenshot.filter(|_| self.image);
        if let Some(shot) = shot {
            let rgb: RgbImage = shot.convert();
            images.push(self.processor.preprocess(&rgb, &self.device)?);
        }
        let text = chat::render(&step_messages(&self.template, ctx, shot.is_some()), true);
        self.finish(&text, images)
    }

    /// A text-only chat of a system and a user turn (no template, no image).
    pub fn encode_chat(&self, system: &str, user: &str) -> Result<Prompt, ModelError> {
        let text = chat::render(
            &[
                Message::text("system", &prompt::defuse(system)),
                Message::text("user", &prompt::defuse(user)),
            ],
            true,
        );
        self.finish(&text, Vec::new())
    }

    fn finish(&self, text: &str, images: Vec<PreparedImage>) -> Result<Prompt, ModelError> {
        let ids = chat::encode(&self.tokenizer, text, &images, self.merge_size)?;
        if ids.is_empty() {
            return Err(ModelError::Input {
                op: PROMPT,
                detail: "the prompt encodes to no tokens".into(),
            });
        }
        Ok(Prompt { ids, images })
    }
}
