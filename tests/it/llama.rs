//! The engine backend against a server this project did not write: llama.cpp's, as PyPI's
//! `llama-cpp-python[server]` runs it on a CPU, serving sega-tiny's text decoder converted to
//! GGUF by `scripts/qwen_text_gguf.py` (PyPI's `gguf`). The same prompt tokenizes into the same
//! ids on both sides, a seeded greedy `segactl rollout --inference openai:URL --engine-flavor
//! llama-cpp --no-image` records the episodes the in-process model records (actions, outputs,
//! per-token log-probabilities), and what llama.cpp cannot do is pinned down: it returns no
//! token ids (so `--learn` is refused up front), no log-probabilities without `top_logprobs`,
//! and it renders an image part as placeholder text rather than refusing it.
//! `SEGA_LLAMA_PYTHON` names a Python with both packages (.ci/run makes a venv); without it the
//! tests say SKIPPED.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use sega_actors::inference::model::chat::{render, Message};
use sega_actors::inference::model::encoder::PromptEncoder;
use sega_actors::prompt::PromptTemplate;

use crate::common::{
    greedy_rollout_args, scratch, segactl_owned, sorted_episodes as episodes, text,
    tiny_model_and_template,
};

/// The name the server answers as (`--model_alias`), and segactl asks for (`--engine-model`).
const ALIAS: &str = "sega-tiny";

/// The Python that has llama.cpp's server and `gguf`, or why there is none.
fn python() -> Result<String, String> {
    let py = std::env::var("SEGA_LLAMA_PYTHON").map_err(|_| {
        "SEGA_LLAMA_PYTHON is not set (a Python with `pip install llama-cpp-python[server] \
         gguf`; .ci/run makes one)"
            .to_string()
    })?;
    let o = Command::new(&py)
        .args(["-c", "import llama_cpp, llama_cpp.server.app, gguf"])
        .output()
        .map_err(|e| format!("SEGA_LLAMA_PYTHON={py} does not run: {e}"))?;
    if !o.status.success() {
        return Err(format!(
            "SEGA_LLAMA_PYTHON={py} lacks llama_cpp[server] or gguf: {}",
            text(&o).trim()
        ));
    }
    Ok(py)
}

/// llama.cpp's server as a child on a free loopback port, killed when dropped.
struct LlamaServer {
    child: Child,
    /// `127.0.0.1:PORT`.
    addr: String,
    log: PathBuf,
}

impl Drop for LlamaServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl LlamaServer {
    /// `openai:` spec of its API.
    fn spec(&self) -> String {
        format!("openai:http://{}/v1", self.addr)
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

/// sega-tiny (2k vocabulary) and the short template in `dir`, its decoder as `dir/tiny.gguf`.
fn tiny_gguf(py: &str, dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (model, template) = tiny_model_and_template(dir);
    let gguf = dir.join("tiny.gguf");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/qwen_text_gguf.py");
    let o = Command::new(py)
        .args([script, model.to_str().unwrap(), gguf.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    (model, template, gguf)
}

/// Starts the server over `gguf` and waits until `GET /v1/models` answers (it loads the model
/// before it listens), or fails with its log.
fn serve(py: &str, gguf: &Path, dir: &Path) -> LlamaServer {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port();
    let log = dir.join("llama-server.log");
    let out = std::fs::File::create(&log).unwrap();
    let child = Command::new(py)
        .args(["-m", "llama_cpp.server", "--model", gguf.to_str().unwrap()])
        .args(["--model_alias", ALIAS, "--host", "127.0.0.1"])
        .args(["--port", &port.to_string()])
        // f32 keys and values (type 0): the KV cache as exact as the in-process model's.
        .args([
            "--n_ctx",
            "4096",
            "--n_threads",
            "2",
            "--type_k",
            "0",
            "--type_v",
            "0",
        ])
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("starting llama_cpp.server");
    let mut server = LlamaServer {
        child,
        addr: format!("127.0.0.1:{port}"),
        log,
    };
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        if let Ok((200, _)) = try_http(&server.addr, "GET", "/v1/models", None) {
            return server;
        }
        if let Some(status) = server.child.try_wait().unwrap() {
            panic!("llama_cpp.server exited ({status}):\n{}", server.log());
        }
        assert!(
            Instant::now() < deadline,
            "llama_cpp.server not ready in 180 s:\n{}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// One test's scratch directory, sega-tiny and its template there, and llama.cpp's server over
/// its GGUF; `None` (said as SKIPPED) without `SEGA_LLAMA_PYTHON`.
struct Setup {
    dir: PathBuf,
    model: PathBuf,
    template: PathBuf,
    server: LlamaServer,
}

fn setup(name: &str) -> Option<Setup> {
    let py = match python() {
        Ok(py) => py,
        Err(why) => {
            eprintln!("SKIPPED: {why}; the engine backend is untested against llama.cpp here");
            return None;
        }
    };
    let dir = scratch("it", name);
    let (model, template, gguf) = tiny_gguf(&py, &dir);
    let server = serve(&py, &gguf, &dir);
    Some(Setup {
        dir,
        model,
        template,
        server,
    })
}

/// One HTTP/1.1 request on a fresh connection: the status and the JSON body.
fn try_http(
    addr: &str,
    method: &str,
    path: &str,
    body: Option<&Value>,
) -> std::io::Result<(u16, Value)> {
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(120)))?;
    let body = body.map(Value::to_string).unwrap_or_default();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    let mut answer = String::new();
    s.read_to_string(&mut answer)?;
    let (head, body) = answer
        .split_once("\r\n\r\n")
        .ok_or_else(|| std::io::Error::other(format!("no HTTP head in {answer:?}")))?;
    let code = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("no status in {head:?}")))?;
    Ok((code, serde_json::from_str(body).unwrap_or(Value::Null)))
}

fn post(server: &LlamaServer, path: &str, body: &Value) -> Value {
    let (code, answer) = try_http(&server.addr, "POST", path, Some(body)).unwrap();
    assert_eq!(code, 200, "{path}: {answer}\n{}", server.log());
    answer
}

/// A system and a user turn of the kind a step sends: SimWorld text, an answer in the SE-GA
/// format, digits, quotes, runs of spaces and newlines, and text outside the BPE's corpus.
const SYSTEM: &str = "You are a GUI agent. Answer with <History_Summary> and <Answer>.";
const USER: &str = "Task: Turn on Wi-Fi, then set an alarm for 07:45.\nScreen: Settings › \
                    Network  [Wi-Fi: off]  [Bluetooth]\n\n<Answer>{'action': 'click', 'value': \
                    '', 'position': [120, 455]}</Answer>\nDon't stop — café 中文 ✓";

/// A greedy chat-completions body for the two turns, as the llama-cpp flavor sends it.
fn chat_body(user: Value) -> Value {
    json!({
        "model": ALIAS,
        "messages": [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}],
        "temperature": 0.0, "max_tokens": 8, "seed": 1,
        "logprobs": true, "top_logprobs": 0, "top_k": 0, "min_p": 0.0, "repeat_penalty": 1.0,
    })
}

#[test]
fn llama_cpp_tokenizes_as_in_process_and_returns_logprobs_but_no_token_ids() {
    let Some(Setup { model, server, .. }) = setup("llama-api") else {
        return;
    };
    let (_, models) = try_http(&server.addr, "GET", "/v1/models", None).unwrap();
    assert_eq!(models["data"][0]["id"], ALIAS, "{models}");

    // The same text, special tokens and all, becomes the same ids on both sides.
    let encoder = PromptEncoder::from_dir(&model, PromptTemplate::default(), false).unwrap();
    let local = encoder.encode_chat(SYSTEM, USER).unwrap().ids;
    let rendered = render(
        &[Message::text("system", SYSTEM), Message::text("user", USER)],
        true,
    );
    let remote = post(&server, "/extras/tokenize", &json!({"input": rendered}));
    let remote: Vec<u32> = serde_json::from_value(remote["tokens"].clone()).unwrap();
    assert_eq!(remote, local, "llama.cpp's ids of {rendered:?}");

    // A completion: the chat template in the GGUF renders the same prompt, one log-probability
    // comes back per completion token, and the answer names the model asked for. Token ids
    // are asked for and not returned: the learner cannot train on what llama.cpp sampled.
    let mut body = chat_body(json!(USER));
    body["return_token_ids"] = json!(true);
    let c = post(&server, "/v1/chat/completions", &body);
    assert_eq!(c["model"], ALIAS, "{c}");
    assert_eq!(c["usage"]["prompt_tokens"], local.len(), "{c}");
    let choice = &c["choices"][0];
    let lp = choice["logprobs"]["content"].as_array().expect("logprobs");
    assert_eq!(lp.len() as u64, c["usage"]["completion_tokens"], "{c}");
    assert!(!lp.is_empty(), "{c}");
    for t in lp {
        let p = t["logprob"].as_f64().unwrap();
        assert!(p.is_finite() && p <= 0.0, "{t}");
    }
    assert!(choice.get("token_ids").is_none() && c.get("prompt_token_ids").is_none());

    // Without `top_logprobs` (what the default flavor sends) there are none at all.
    body.as_object_mut().unwrap().remove("top_logprobs");
    let c = post(&server, "/v1/chat/completions", &body);
    assert!(c["choices"][0]["logprobs"].is_null(), "{c}");

    // An image part is not refused: the template renders its placeholder as text (three
    // tokens) and the pixels go nowhere, which is why the test rollouts run `--no-image`.
    let png = "data:image/png;base64,iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAIAAACQd1PeAAAADElEQVR4nGP4z8AAAAMBAQDJ/pLvAAAAAElFTkSuQmCC";
    let parts =
        json!([{"type": "image_url", "image_url": {"url": png}}, {"type": "text", "text": USER}]);
    let c = post(&server, "/v1/chat/completions", &chat_body(parts));
    assert_eq!(c["usage"]["prompt_tokens"], local.len() + 3, "{c}");
}

/// A seeded greedy one-worker `--no-image` rollout of six short tasks (`clock.alarm` names
/// five templates) into `dir/run_id`, with a memory of its own (TTME's contexts and the
/// reflections written through the same backend must come out the same too) and `extra` flags.
fn rollout(
    dir: &Path,
    model: &Path,
    template: &Path,
    run_id: &str,
    extra: &[&str],
) -> std::process::Output {
    let mut args = greedy_rollout_args(dir, model, template, run_id);
    let memory = dir.join(format!("{run_id}-memory"));
    args.extend(["--no-image".into(), "--memory".into()]);
    args.push(memory.to_str().unwrap().into());
    args.extend(extra.iter().map(|a| a.to_string()));
    segactl_owned(&args)
}

#[test]
fn a_greedy_rollout_through_llama_cpp_records_the_in_process_episodes() {
    let Some(Setup {
        dir,
        model,
        template,
        server,
    }) = setup("llama-rollout")
    else {
        return;
    };
    let spec = server.spec();
    let engine = [
        "--inference",
        &spec,
        "--engine-model",
        ALIAS,
        "--engine-flavor",
        "llama-cpp",
    ];
    let o = rollout(&dir, &model, &template, "llama", &engine);
    assert!(o.status.success(), "{}\n{}", text(&o), server.log());
    assert!(text(&o).contains("policy: engine"), "{}", text(&o));
    let o = rollout(&dir, &model, &template, "local", &[]);
    assert!(o.status.success(), "{}", text(&o));
    let (local, remote) = (episodes(&dir.join("local")), episodes(&dir.join("llama")));
    assert_eq!(local.len(), 6);
    assert_eq!(remote.len(), local.len(), "no episode lost");
    for (a, b) in local.iter().zip(&remote) {
        assert_eq!(a["episode_id"], b["episode_id"]);
        assert_eq!(b["policy"], "engine");
        assert!(b["error"].is_null(), "{b}");
        let (sa, sb) = (
            a["steps"].as_array().unwrap(),
            b["steps"].as_array().unwrap(),
        );
        assert_eq!(sa.len(), sb.len(), "{b}");
        for (x, y) in sa.iter().zip(sb) {
            same_step(x, y);
        }
    }
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(dir.join("llama/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["settings"]["engine"]["inference"], spec);
    assert_eq!(manifest["settings"]["engine"]["flavor_name"], "llama-cpp");
    refusals(&dir, &model, &template, &spec);
}

/// A step through llama.cpp is the in-process step: the same output read into the same
/// action (a format error for an untrained model, played as a wait), and one log-probability
/// per generated token, equal up to the two float implementations' rounding.
fn same_step(local: &Value, remote: &Value) {
    assert_eq!(
        (&local["action"], &local["output"], &local["format_error"]),
        (
            &remote["action"],
            &remote["output"],
            &remote["format_error"]
        ),
        "in-process {local}\nllama.cpp {remote}"
    );
    let (lx, ly) = (
        local["logprobs"].as_array().unwrap(),
        remote["logprobs"].as_array().unwrap(),
    );
    assert!(!ly.is_empty() && lx.len() == ly.len(), "{local}\n{remote}");
    for (p, q) in lx.iter().zip(ly) {
        let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
        assert!(
            (p - q).abs() < 1e-3,
            "log-prob {p} in-process vs {q} through llama.cpp"
        );
    }
}

/// What llama.cpp's server cannot do, said clearly: without the flavor every step's answer
/// lacks log-probabilities, a per-step engine error (an episode that fails its attempts is
/// recorded as given up with inference as the cause; its worker retires after 8 failures in a
/// row, leaving the rest to `--resume`), and `--learn` is refused before anything runs.
fn refusals(dir: &Path, model: &Path, template: &Path, spec: &str) {
    let plain = [
        "--inference",
        spec,
        "--engine-model",
        ALIAS,
        "--engine-retries",
        "0",
    ];
    let o = rollout(dir, model, template, "plain", &plain);
    assert!(
        text(&o).contains("chat completion: gave up"),
        "{}",
        text(&o)
    );
    let recs = episodes(&dir.join("plain"));
    assert!(!recs.is_empty(), "{}", text(&o));
    for r in &recs {
        assert!(
            r["error"]
                .as_str()
                .unwrap_or_default()
                .contains("inference"),
            "{r}"
        );
    }
    let learn = dir.join("learn");
    let o = rollout(
        dir,
        model,
        template,
        "learn",
        &[
            "--inference",
            spec,
            "--engine-flavor",
            "llama-cpp",
            "--learn",
            learn.to_str().unwrap(),
        ],
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("returns no token ids"), "{}", text(&o));
}
