#!/usr/bin/env python3
"""Loads an icod model checkpoint with Python's `safetensors` package and prints, as JSON, its
tensor names with shapes and its agent config — what a researcher leaving Rust would do.

Usage: python3 scripts/check_checkpoint.py FILE.safetensors   (needs: pip install safetensors numpy)
"""
import json
import sys

from safetensors import safe_open


def main(path):
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
        shapes = {k: list(f.get_tensor(k).shape) for k in f.keys()}
    print(json.dumps({"config": json.loads(meta["icod.agent_config"]), "tensors": shapes}))


if __name__ == "__main__":
    main(sys.argv[1])
