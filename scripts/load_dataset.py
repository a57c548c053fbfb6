#!/usr/bin/env python3
"""Loads a `segactl data build` directory with HF `datasets`, as a user would, and checks it.

    python3 scripts/load_dataset.py DIR

Both splits load with `load_dataset("json", data_files=...)`; the `image` column (paths
relative to DIR) is made absolute and cast to `Image()`, and every image decodes. The row
counts must match the dataset card (`dataset.json`). Exits non-zero on any mismatch.
"""

import json
import os
import sys

from datasets import Image, load_dataset


def main(root: str) -> None:
    with open(os.path.join(root, "dataset.json")) as f:
        card = json.load(f)
    assert card["format"] == "sega-dataset/1", card["format"]
    for split in ("ground", "evolve"):
        info = card[split]
        ds = load_dataset("json", data_files=os.path.join(root, info["file"]), split="train")
        assert len(ds) == info["rows"], (split, len(ds), info["rows"])
        if len(ds) == 0:
            print(f"{split}: 0 rows")
            continue
        ds = ds.map(lambda r: {"image": os.path.join(root, r["image"])})
        ds = ds.cast_column("image", Image())
        sizes = set()
        for row in ds:
            img = row["image"]
            img.load()
            sizes.add(img.size)
            json.loads(row["action"])
        sources = {}
        for s in ds["source"]:
            sources[s] = sources.get(s, 0) + 1
        assert sources == info["by_source"], (split, sources, info["by_source"])
        print(f"{split}: {len(ds)} rows, sources {sources}, image sizes {sorted(sizes)}")


if __name__ == "__main__":
    main(sys.argv[1])
