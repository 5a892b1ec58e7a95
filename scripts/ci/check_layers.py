#!/usr/bin/env python3
"""Checks the workspace's internal dependency graph against the allowed edges.

The allowed edges are declared in ONE place: the fenced ```layers block of
ARCHITECTURE.md. Each line of that block is

    crate: dep dep dep

meaning `crate` may depend on exactly those workspace crates (an empty right-hand side
means: on no workspace crate). `#` starts a comment. Every workspace member must have a
line, and every name in the block must be a workspace member.

The actual graph comes from `cargo metadata --format-version 1 --no-deps`: every
dependency of a workspace member on another workspace member counts, whatever its kind
(normal, dev or build) or target. The script exits 1 naming each offending edge.

Python 3 standard library only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

KINDS = {None: "normal", "dev": "dev", "build": "build"}
BLOCK_RE = re.compile(r"^```layers[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def parse_layers(text: str, source: str) -> dict[str, set[str]]:
    """Parses the ```layers block: {crate: allowed workspace deps}."""
    blocks = BLOCK_RE.findall(text)
    if len(blocks) != 1:
        sys.exit(f"check_layers: {source} must contain exactly one ```layers block, found {len(blocks)}")
    allowed: dict[str, set[str]] = {}
    for n, raw in enumerate(blocks[0].splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            sys.exit(f"check_layers: {source} layers block line {n}: expected 'crate: dep dep', got {raw!r}")
        crate, deps = line.split(":", 1)
        crate = crate.strip()
        if crate in allowed:
            sys.exit(f"check_layers: {source} layers block declares {crate} twice")
        allowed[crate] = set(deps.split())
    return allowed


def find_cycle(allowed: dict[str, set[str]]) -> list[str] | None:
    """A cycle in the declared graph, if any (the layers must form a DAG)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(c: str) -> list[str] | None:
        state[c] = 1
        stack.append(c)
        for d in sorted(allowed.get(c, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state:
                cyc = visit(d)
                if cyc:
                    return cyc
        stack.pop()
        state[c] = 2
        return None

    for c in sorted(allowed):
        if c not in state:
            cyc = visit(c)
            if cyc:
                return cyc
    return None


def cargo_metadata(root: Path) -> dict:
    cargo = os.environ.get("CARGO", "cargo")
    out = subprocess.run(
        [cargo, "metadata", "--format-version", "1", "--no-deps"],
        cwd=root,
        check=True,
        stdout=subprocess.PIPE,
    ).stdout
    return json.loads(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[2])
    ap.add_argument("--architecture", type=Path, help="default: ROOT/ARCHITECTURE.md")
    ap.add_argument("--metadata", type=Path, help="read cargo metadata JSON from this file")
    args = ap.parse_args()
    arch = args.architecture or args.root / "ARCHITECTURE.md"
    allowed = parse_layers(arch.read_text(encoding="utf-8"), str(arch))

    meta = json.loads(args.metadata.read_text()) if args.metadata else cargo_metadata(args.root)
    members = set(meta["workspace_members"])
    packages = {p["name"]: p for p in meta["packages"] if p["id"] in members}

    errors: list[str] = []
    for name in sorted(set(packages) - set(allowed)):
        errors.append(f"workspace crate {name} has no line in the layers block of {arch.name}")
    for name in sorted(set(allowed) - set(packages)):
        errors.append(f"the layers block of {arch.name} names {name}, which is not a workspace crate")
    for name, deps in sorted(allowed.items()):
        for d in sorted(deps - set(packages)):
            errors.append(f"the layers block of {arch.name} lets {name} depend on {d}, which is not a workspace crate")
    cycle = find_cycle(allowed)
    if cycle:
        errors.append(f"the layers block of {arch.name} has a cycle: {' -> '.join(cycle)}")

    edges = 0
    for name, pkg in sorted(packages.items()):
        if name not in allowed:
            continue  # reported above: the crate has no line
        manifest = os.path.relpath(pkg["manifest_path"], args.root)
        for dep in pkg["dependencies"]:
            if dep["name"] not in packages:
                continue
            edges += 1
            if dep["name"] in allowed[name]:
                continue
            kind = KINDS.get(dep["kind"], dep["kind"])
            target = f" (target {dep['target']})" if dep.get("target") else ""
            may = ", ".join(sorted(allowed[name])) or "no workspace crate"
            errors.append(
                f"forbidden edge {name} -> {dep['name']} ({kind} dependency{target} in {manifest}); "
                f"{name} may depend on: {may}"
            )

    if errors:
        for e in errors:
            print(f"check_layers: error: {e}", file=sys.stderr)
        print(
            f"check_layers: {len(errors)} problem(s). The allowed edges are the ```layers block "
            f"of {arch.name}: change the dependency, or (if the architecture really changes) that block.",
            file=sys.stderr,
        )
        return 1
    print(f"check_layers: {edges} workspace-internal edges across {len(packages)} crates, all allowed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
