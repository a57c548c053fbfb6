//! The OpenAI-compatible chat-completions API, both ways: [`serve`] puts the embedded model
//! behind it (`segactl serve`), and the engine backend ([`crate::inference::engine`]) sends the
//! policy's steps to any server that speaks it (vLLM, SGLang, llama.cpp, `segactl serve`).
//! [`wire`] is the JSON, [`request`] checks a request, [`response`] writes an answer,
//! [`registry`] tracks the adapters loaded through `/v1/load_lora_adapter`.

pub mod registry;
pub mod request;
pub mod response;
pub mod serve;
pub mod wire;
