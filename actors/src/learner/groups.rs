//! The online learner's GRPO groups: G completions of each context, sampled where the rollout's
//! policy is served. On the in-process model thread each is a [`GenerationRequest`] that joins
//! the rollouts' continuous batch; through an OpenAI-compatible engine each is a chat
//! completion of the same prompt (the one [`PromptEncoder`](crate::inference::model::encoder)
//! renders), whose token ids and per-token log-probabilities (π_old) come back with it. Either
//! way an answer carries the version of the weights that wrote it.

use std::time::Duration;

use crossbeam_channel::RecvTimeoutError;
use image::RgbaImage;

use super::LearnerError;
use crate::inference::model::generate::GenerationRequest;
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model::vlm::Prompt;
use crate::prompt::PromptContext;
use crate::protocol::learner::SamplingServer;

/// One context's group to sample: its prompt as the learner encoded it (what it scores), the
/// context and screenshot it came from (what an engine is sent), and one sampling setting per
/// member.
pub struct GroupRequest<'a> {
    pub prompt: &'a Prompt,
    pub context: &'a PromptContext,
    pub screenshot: Option<&'a RgbaImage>,
    pub sampling: Vec<SamplingParams>,
}

/// One sampled completion.
#[derive(Clone, Debug, PartialEq)]
pub struct Answer {
    pub tokens: Vec<u32>,
    pub logprobs: Vec<f32>,
    /// The policy version of the weights that wrote it.
    pub version: u64,
}

/// How each group fared: its answers, or why one of them failed (the context is then dropped).
pub type Groups = Vec<Result<Vec<Answer>, String>>;

/// What every group shares.
#[derive(Clone, Debug)]
pub struct GroupSettings {
    pub max_new_tokens: usize,
    /// The end-of-turn tokens (the in-process model stops there; an engine does by itself).
    pub stop_tokens: Vec<u32>,
    /// How long one answer may take.
    pub timeout: Duration,
}

/// Samples every group on `server`; `Ok(None)` when the model thread went away mid-step (the
/// caller asks for another server and retries the contexts whole).
pub fn sample_groups(
    server: &SamplingServer,
    groups: &[GroupRequest],
    s: &GroupSettings,
) -> Result<Option<Groups>, LearnerError> {
    match server {
        SamplingServer::Model(server) => {
            // Every request is queued before any is waited on, so they batch together.
            let waiting: Vec<Vec<_>> = groups
                .iter()
                .map(|g| {
                    g.sampling
                        .iter()
                        .map(|sampling| {
                            server.generate(GenerationRequest {
                                prompt: g.prompt.clone(),
                                sampling: sampling.clone(),
                                max_new_tokens: s.max_new_tokens,
                                stop_tokens: s.stop_tokens.clone(),
                                stop_strings: Vec::new(),
                            })
                        })
                        .collect()
                })
                .collect();
            let mut out = Vec::with_capacity(groups.len());
            for replies in waiting {
                let mut group = Ok(Vec::with_capacity(replies.len()));
                for rx in replies {
                    let answer = match rx.recv_timeout(s.timeout) {
                        Ok(answer) => answer,
                        Err(RecvTimeoutError::Disconnected) => return Ok(None),
                        Err(RecvTimeoutError::Timeout) => return Err(silent(s.timeout)),
                    };
                    match (answer, &mut group) {
                        (Ok(done), Ok(group)) => group.push(Answer {
                            tokens: done.generation.tokens,
                            logprobs: done.generation.logprobs,
                            version: done.version,
                        }),
                        (Err(e), group) => *group = Err(e.to_string()),
                        (Ok(_), Err(_)) => {}
                    }
                }
                out.push(group);
            }
            Ok(Some(out))
        }
        SamplingServer::Engine { policy, runtime } => {
            Ok(Some(runtime.block_on(engine_groups(policy, groups, s))?))
        }
    }
}

fn silent(timeout: Duration) -> LearnerError {
    LearnerError::data(
        "sample a GRPO group".into(),
        format!("the server did not answer within {timeout:?}"),
    )
}

/// Every member of every group sent at once (the engine batches them; the client bounds the
/// requests in flight), each engine answer's prompt token ids checked against the learner's.
async fn engine_groups(
    policy: &crate::inference::engine::policy::EnginePolicy,
    groups: &[GroupRequest<'_>],
    s: &GroupSettings,
) -> Result<Groups, LearnerError> {
    let mut waiting = Vec::with_capacity(groups.len());
    for g in groups {
        let mut members = Vec::with_capacity(g.sampling.len());
        for sampling in &g.sampling {
            let request = policy
                .group_request(g.context, g.screenshot, sampling, s.max_new_tokens)
                .map_err(|e| LearnerError::data_from("sample a GRPO group".into(), e));
            let policy = policy.clone();
            let timeout = s.timeout;
            members.push(tokio::spawn(async move {
                tokio::time::timeout(timeout, policy.sample(request?))
                    .await
                    .map_err(|_| silent(timeout))?
                    .map_err(|e| LearnerError::data_from("sample a GRPO group".into(), e))
            }));
        }
        waiting.push(members);
    }
    let mut out = Vec::with_capacity(groups.len());
    for (g, members) in groups.iter().zip(waiting) {
        let mut group = Ok(Vec::with_capacity(members.len()));
        for member in members {
            let answer = member.await.map_err(|e| {
                LearnerError::data(
                    "sample a GRPO group".into(),
                    format!("the task failed: {e}"),
                )
            })?;
            match (answer, &mut group) {
                (Ok(a), Ok(group)) => {
                    policy.check(&g.prompt.ids, a.prompt_ids.as_deref());
                    group.push(Answer {
                        tokens: a.tokens,
                        logprobs: a.logprobs,
                        version: a.version,
                    });
                }
                (Err(e), group) => *group = Err(e.to_string()),
                (Ok(_), Err(_)) => {}
            }
        }
        out.push(group);
    }
    Ok(out)
}
