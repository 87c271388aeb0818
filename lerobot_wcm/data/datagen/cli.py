"""`lerobot-wcm make-dataset <generator> [--flag=value ...]`."""

from __future__ import annotations

import sys

GENERATORS = {
    "toy": ("lerobot_wcm.data.datagen.toy", "ToyGenConfig"),
    "metaworld": ("lerobot_wcm.data.datagen.metaworld", "MetaWorldGenConfig"),
}


def main(argv: list[str]) -> None:
    import importlib

    import draccus

    if not argv or argv[0] not in GENERATORS:
        print(f"usage: lerobot-wcm make-dataset {{{','.join(GENERATORS)}}} --output_dir=PATH [...]", file=sys.stderr)
        raise SystemExit(2)
    module = importlib.import_module(GENERATORS[argv[0]][0])
    cfg = draccus.parse(getattr(module, GENERATORS[argv[0]][1]), args=argv[1:])
    print(f"Dataset written to {module.generate(cfg)}")
