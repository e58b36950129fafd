"""``mfcx presets``: the built-in problems (and, with ``--keys``, every config key). No numpy, no JAX."""

from __future__ import annotations

import argparse


def cmd_presets(args: argparse.Namespace) -> int:
    from .._config import config_keys
    from .._presets import PRESET_NOTES, PRESETS

    print(f"{'preset':20s} description")
    for name in PRESETS:
        print(f"{name:20s} {PRESET_NOTES.get(name, '')}")
    if args.keys:
        keys = config_keys()
        width = max(len(key) for key, _ in keys)
        print("\nconfig keys (TOML [section] and [section.table] keys, or --set key=value):")
        for key, doc in keys:
            print(f"  {key:{width}s}  {doc}")
    return 0
