//! A finished generation as an OpenAI chat completion: the text (end-of-turn token dropped,
//! the stop string trimmed unless asked to keep it), per-token log-probabilities, usage, and
//! the policy version that produced it in `system_fingerprint`, and the prompt's and answer's
//! token ids when asked for (vLLM's `return_token_ids`).

use tokenizers::Tokenizer;

use super::request::ChatInput;
use super::wire::{AssistantMessage, ChatCompletion, Choice, ChoiceLogprobs, TokenLogprob, Usage};
use crate::inference::model::generate::FinishReason;
use crate::inference::model::server::Completion;

/// The completion of `input`; `id` is (sequence number, creation time in seconds).
pub fn completion(
    input: &ChatInput,
    done: &Completion,
    tokenizer: &Tokenizer,
    stop_tokens: &[u32],
    prompt_ids: &[u32],
    id: (u64, u64),
) -> ChatCompletion {
    let prompt_tokens = prompt_ids.len();
    let g = &done.generation;
    let kept: Vec<u32> = g
        .tokens
        .iter()
        .copied()
        .filter(|t| !stop_tokens.contains(t))
        .collect();
    let mut text = tokenizer.decode(&kept, true).unwrap_or_default();
    let (finish, stop_reason) = match &g.finish {
        FinishReason::StopString(s) => {
            if !input.keep_stop {
                if let Some(at) = text.find(s.as_str()) {
                    text.truncate(at);
                }
            }
            ("stop", Some(serde_json::Value::from(s.clone())))
        }
        FinishReason::StopToken(t) => ("stop", Some(serde_json::Value::from(*t))),
        FinishReason::Length => ("length", None),
    };
    let logprobs = input.logprobs.then(|| ChoiceLogprobs {
        content: g
            .tokens
            .iter()
            .zip(&g.logprobs)
            .map(|(&t, &lp)| {
                let token = tokenizer.decode(&[t], false).unwrap_or_default();
                TokenLogprob {
                    bytes: Some(token.as_bytes().to_vec()),
                    token,
                    logprob: lp,
                    top_logprobs: Vec::new(),
                }
            })
            .collect(),
    });
    ChatCompletion {
        id: format!("chatcmpl-{}", id.0),
        object: "chat.completion".into(),
        created: id.1,
        model: input.model.clone(),
        choices: vec![Choice {
            index: 0,
            message: AssistantMessage {
                role: "assistant".into(),
                content: Some(text),
            },
            logprobs,
            finish_reason: Some(finish.into()),
            stop_reason,
            token_ids: input.token_ids.then(|| g.tokens.clone()),
        }],
        usage: Some(Usage {
            prompt_tokens,
            completion_tokens: g.tokens.len(),
            total_tokens: prompt_tokens + g.tokens.len(),
        }),
        system_fingerprint: Some(format!("sega-v{}", done.version)),
        prompt_token_ids: input.token_ids.then(|| prompt_ids.to_vec()),
    }
}
