#!/usr/bin/env python3
"""Writes the text decoder of a Qwen2 / Qwen2.5-VL checkpoint directory as a GGUF file that
llama.cpp serves (architecture `qwen2`), with the `gguf` package alone (no torch):

    python3 scripts/qwen_text_gguf.py MODEL_DIR OUT.gguf

MODEL_DIR is what `segactl model init` writes (config.json, one f32 or f16 model.safetensors,
tokenizer.json, chat_template.jinja). The vision tower is left out: llama.cpp serves the result
as a text-only model, so point segactl at it with `--no-image`. The weights are kept in their
own precision (f32 for sega-tiny), so llama.cpp computes what the in-process model does up to
float rounding. The tokenizer goes in as llama.cpp's byte-level BPE with Qwen2's
pre-tokenizer, the special tokens as control tokens, and the chat template beside it.

Only what sega-tiny needs is handled: one safetensors file, f32/f16/bf16 tensors, a flat or
nested (`text_config`) config.json. Exits non-zero when the checkpoint is something else.
"""

import json
import os
import struct
import sys

import numpy as np
import gguf

DTYPES = {"F32": np.float32, "F16": np.float16}


def read_safetensors(path):
    """The tensors of one .safetensors file as numpy arrays (bf16 widened to f32)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        start, end = meta["data_offsets"]
        raw = data[start:end]
        if meta["dtype"] == "BF16":
            a = (np.frombuffer(raw, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)
        elif meta["dtype"] in DTYPES:
            a = np.frombuffer(raw, dtype=DTYPES[meta["dtype"]])
        else:
            sys.exit(f"{path}: {name} is {meta['dtype']}, not f32, f16 or bf16")
        out[name] = a.reshape(meta["shape"])
    return out


def text_config(cfg):
    """The decoder's settings, from the published flat layout or a nested `text_config`."""
    t = cfg.get("text_config", cfg)
    theta = t.get("rope_theta", (t.get("rope_parameters") or {}).get("rope_theta", 10000.0))
    return {
        "hidden": t["hidden_size"],
        "ffn": t["intermediate_size"],
        "layers": t["num_hidden_layers"],
        "heads": t["num_attention_heads"],
        "kv_heads": t["num_key_value_heads"],
        "eps": t["rms_norm_eps"],
        "theta": float(theta),
        "context": t.get("max_position_embeddings", 4096),
        "tied": cfg.get("tie_word_embeddings", t.get("tie_word_embeddings", False)),
        "eos": cfg.get("eos_token_id", t.get("eos_token_id")),
        "bos": cfg.get("bos_token_id", t.get("bos_token_id")),
        "pad": cfg.get("pad_token_id", t.get("pad_token_id")),
    }


def add_tokenizer(w, model_dir):
    """tokenizer.json's byte-level BPE as llama.cpp's `gpt2` vocabulary."""
    with open(os.path.join(model_dir, "tokenizer.json")) as f:
        tok = json.load(f)
    model = tok["model"]
    if model.get("type") != "BPE":
        sys.exit(f"{model_dir}: the tokenizer is {model.get('type')}, not a byte-level BPE")
    by_id = {i: t for t, i in model["vocab"].items()}
    special = {}
    for a in tok.get("added_tokens", []):
        by_id[a["id"]] = a["content"]
        special[a["id"]] = a.get("special", False)
    tokens, types = [], []
    for i in range(max(by_id) + 1):
        if i not in by_id:
            tokens.append(f"[PAD{i}]")
            types.append(gguf.TokenType.UNUSED)
        elif i in special:
            tokens.append(by_id[i])
            types.append(gguf.TokenType.CONTROL if special[i] else gguf.TokenType.USER_DEFINED)
        else:
            tokens.append(by_id[i])
            types.append(gguf.TokenType.NORMAL)
    merges = [m if isinstance(m, str) else " ".join(m) for m in model["merges"]]
    w.add_tokenizer_model("gpt2")
    w.add_tokenizer_pre("qwen2")
    w.add_token_list(tokens)
    w.add_token_types(types)
    w.add_token_merges(merges)
    return len(tokens)


def add_weights(w, tensors, c):
    """The decoder's tensors under llama.cpp's names; the vision tower's are skipped."""
    names = gguf.get_tensor_name_map(gguf.MODEL_ARCH.QWEN2, c["layers"])
    written = 0
    for name in sorted(tensors):
        if name.startswith(("visual.", "model.visual.")):
            continue
        hf = name.replace("model.language_model.", "model.")
        if hf == "lm_head.weight" and c["tied"]:
            continue
        new = names.get_name(hf, try_suffixes=(".weight", ".bias"))
        if new is None:
            sys.exit(f"no llama.cpp name for {name}")
        a = tensors[name]
        if a.ndim == 1 and a.dtype != np.float32:
            a = a.astype(np.float32)  # norms and biases are f32 in GGUF
        w.add_tensor(new, np.ascontiguousarray(a))
        written += 1
    return written


def main(model_dir, out):
    with open(os.path.join(model_dir, "config.json")) as f:
        c = text_config(json.load(f))
    tensors = read_safetensors(os.path.join(model_dir, "model.safetensors"))
    w = gguf.GGUFWriter(out, "qwen2")
    w.add_name(os.path.basename(os.path.normpath(model_dir)))
    w.add_context_length(c["context"])
    w.add_embedding_length(c["hidden"])
    w.add_feed_forward_length(c["ffn"])
    w.add_block_count(c["layers"])
    w.add_head_count(c["heads"])
    w.add_head_count_kv(c["kv_heads"])
    w.add_rope_freq_base(c["theta"])
    w.add_layer_norm_rms_eps(c["eps"])
    f32 = all(a.dtype == np.float32 for a in tensors.values())
    w.add_file_type(gguf.LlamaFileType.ALL_F32 if f32 else gguf.LlamaFileType.MOSTLY_F16)
    vocab = add_tokenizer(w, model_dir)
    w.add_bos_token_id(c["bos"])
    w.add_eos_token_id(c["eos"])
    if c["pad"] is not None:
        w.add_pad_token_id(c["pad"])
    w.add_add_bos_token(False)
    with open(os.path.join(model_dir, "chat_template.jinja")) as f:
        w.add_chat_template(f.read())
    written = add_weights(w, tensors, c)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    print(f"{out}: {written} tensors, vocabulary {vocab}, {c['layers']} layers x {c['hidden']}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
