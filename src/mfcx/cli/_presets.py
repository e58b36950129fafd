"""``mfcx presets``: the built-in problems (and, with ``--keys``, every config key). No numpy, no JAX."""

from __future__ import annotations

import argparse


def cmd_presets(args: argparse.Namespace) -> int:
    from .._config import SECTIONS, field_help
    from .._presets import PRESET_NOTES, PRESETS

    print(f"{'preset':20s} description")
    for name in PRESETS:
        print(f"{name:20s} {PRESET_NOTES.get(name, '')}")
    if args.keys:
        print("\nconfig keys (TOML sections or --set section.key=value):")
        for section, cls in SECTIONS.items():
            for key, doc in field_help(cls).items():
                print(f"  {section}.{key:18s} {doc}")
    return 0
