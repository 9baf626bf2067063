"""Rewrite the code deps of every stage in dvc.yaml from the import graph.

    python scripts/dvc_deps.py           # rewrite dvc.yaml in place
    python scripts/dvc_deps.py --check   # exit 1 if it would change

Each stage's deps become: its stage script(s), then every ``pipeline/``
module (and data file next to one) that its ``python -m`` command imports,
transitively, then its data deps as they were. The derivation (pipeline/tools/import_graph.py) is the
one tests/test_structure.py checks, so the two cannot disagree.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ruamel.yaml import YAML  # noqa: E402

from pipeline.tools.import_graph import required_deps  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="only report whether dvc.yaml is up to date")
    args = parser.parse_args()
    yaml = YAML()
    yaml.preserve_quotes = True
    yaml.width = 200
    path = REPO / "dvc.yaml"
    doc = yaml.load(path.read_text())
    for stage in doc["stages"].values():
        body = stage.get("do", stage)
        code = sorted(str(p.relative_to(REPO)) for p in required_deps(body))
        data = [d for d in body.get("deps", []) if not str(d).startswith(("pipeline/", "stages/"))]
        body["deps"] = [c for c in code if c.startswith("stages/")] + [c for c in code if c.startswith("pipeline/")] + data
    out = io.StringIO()
    yaml.dump(doc, out)
    if out.getvalue() == path.read_text():
        print("dvc.yaml: code deps up to date")
        return 0
    if args.check:
        print("dvc.yaml: code deps out of date; run python scripts/dvc_deps.py")
        return 1
    path.write_text(out.getvalue())
    print("dvc.yaml: code deps rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main())
