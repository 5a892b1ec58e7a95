#!/usr/bin/env python3
"""Reports every Rust function longer than a threshold, outside test code.

A function's length is the number of lines from the line of its `fn` keyword to the line
of its closing brace, both included. Test code is skipped: files under a `tests/` folder,
files named `*_tests.rs` or `tests.rs`, and every item carrying `#[cfg(test)]` or a
`#[...test]` attribute (a whole `#[cfg(test)] mod tests { ... }` included). Comments,
string and character literals are blanked before the scan, so braces inside them don't
count. `target/` and hidden folders are not scanned.

    scripts/ci/fn_lengths.py             # list functions over 80 lines, exit 0
    scripts/ci/fn_lengths.py --max 80    # the same, and exit 1 if there is any

Python 3 standard library only.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

DEFAULT_THRESHOLD = 80
FN_RE = re.compile(r"\bfn\s+([A-Za-z_][A-Za-z0-9_]*)")
# An attribute that marks the next item as test code: #[cfg(test)], #[test], #[tokio::test(..)].
TEST_ATTR_RE = re.compile(r"#\s*\[\s*(?:cfg\s*\(\s*test\s*\)|(?:[A-Za-z_][A-Za-z0-9_]*\s*::\s*)*test\b)")


def blank(src: str) -> str:
    """`src` with comments and string/char literals replaced by spaces (newlines kept)."""
    out = list(src)
    n = len(src)
    i = 0

    def wipe(a: int, b: int) -> None:
        for k in range(a, min(b, n)):
            if out[k] != "\n":
                out[k] = " "

    while i < n:
        c = src[i]
        if c == "/" and src.startswith("//", i):
            j = src.find("\n", i)
            j = n if j < 0 else j
            wipe(i, j)
            i = j
        elif c == "/" and src.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if src.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif src.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            wipe(i, j)
            i = j
        elif c in "rbc" and (i == 0 or not (src[i - 1].isalnum() or src[i - 1] == "_")):
            # Raw strings r"..", r#".."#, br".." and cr"..", or a byte/C string b".." c"..".
            m = re.compile(r"(?:b|c)?r(#*)\"").match(src, i)
            if m:
                end = src.find('"' + m.group(1), m.end())
                end = n if end < 0 else end + 1 + len(m.group(1))
                wipe(i, end)
                i = end
            elif c in "bc" and src.startswith('"', i + 1):
                i = skip_string(src, i + 1, wipe)
            elif c == "b" and src.startswith("'", i + 1):
                i = skip_char(src, i + 1, wipe)
            else:
                i += 1
        elif c == '"':
            i = skip_string(src, i, wipe)
        elif c == "'":
            i = skip_char(src, i, wipe)
        else:
            i += 1
    return "".join(out)


def skip_string(src: str, i: int, wipe) -> int:
    """`src[i]` is the opening quote of a (non-raw) string; returns the index past its end."""
    j = i + 1
    while j < len(src) and src[j] != '"':
        j += 2 if src[j] == "\\" else 1
    wipe(i, j + 1)
    return j + 1


def skip_char(src: str, i: int, wipe) -> int:
    """`src[i]` is a quote: a char literal ('x', '\\n', '\\u{..}') is blanked, a lifetime is not."""
    if src.startswith("\\", i + 1):
        j = src.find("'", i + 2)
        if j < 0:
            return i + 1
        wipe(i, j + 1)
        return j + 1
    if i + 2 < len(src) and src[i + 2] == "'":
        wipe(i, i + 3)
        return i + 3
    return i + 1  # a lifetime or a label


def body_span(code: str, start: int) -> tuple[int, int] | None:
    """From `start`, the (open, close) indices of the item's body braces, or None for `;`."""
    depth = 0  # of () and []; a `;` inside `[u8; 4]` does not end the item
    i, n = start, len(code)
    while i < n:
        c = code[i]
        if c in "([":
            depth += 1
        elif c in ")]":
            depth -= 1
        elif depth == 0 and c == ";":
            return None
        elif depth == 0 and c == "{":
            level, j = 0, i
            while j < n:
                if code[j] == "{":
                    level += 1
                elif code[j] == "}":
                    level -= 1
                    if level == 0:
                        return i, j
                j += 1
            return i, n - 1
        i += 1
    return None


def attr_end(code: str, i: int) -> int:
    """`code[i]` is the `#` of an attribute; returns the index past its closing `]`."""
    j = code.index("[", i)
    depth = 0
    while j < len(code):
        if code[j] == "[":
            depth += 1
        elif code[j] == "]":
            depth -= 1
            if depth == 0:
                return j + 1
        j += 1
    return len(code)


def long_functions(path: Path, threshold: int) -> list[tuple[int, int, str]]:
    """(length, line, name) of every function in `path` over `threshold` lines, outside test code."""
    code = blank(path.read_text(encoding="utf-8"))
    line_of = _line_index(code)
    skipped: list[tuple[int, int]] = []
    for m in TEST_ATTR_RE.finditer(code):
        span = body_span(code, attr_end(code, m.start()))
        if span:
            skipped.append((m.start(), span[1]))
    found = []
    for m in FN_RE.finditer(code):
        if any(a <= m.start() <= b for a, b in skipped):
            continue
        span = body_span(code, m.end())
        if span is None:
            continue  # a declaration without a body (trait method, extern fn)
        first, last = line_of(m.start()), line_of(span[1])
        length = last - first + 1
        if length > threshold:
            found.append((length, first, m.group(1)))
    return found


def _line_index(text: str):
    starts = [0] + [i + 1 for i, c in enumerate(text) if c == "\n"]

    def line_of(pos: int) -> int:
        lo, hi = 0, len(starts)
        while lo + 1 < hi:
            mid = (lo + hi) // 2
            if starts[mid] <= pos:
                lo = mid
            else:
                hi = mid
        return lo + 1

    return line_of


def rust_files(root: Path):
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        dirnames[:] = sorted(d for d in dirnames if d != "target" and not d.startswith(".") and d != "tests")
        for f in sorted(filenames):
            if f.endswith(".rs") and not f.endswith("_tests.rs") and f != "tests.rs":
                yield rel / f


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max", type=int, help="fail (exit 1) if any function is longer than this")
    ap.add_argument("--threshold", type=int, help=f"report functions longer than this (default: --max or {DEFAULT_THRESHOLD})")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[2])
    args = ap.parse_args()
    threshold = args.threshold if args.threshold is not None else (args.max if args.max is not None else DEFAULT_THRESHOLD)

    rows = []
    for rel in rust_files(args.root):
        for length, line, name in long_functions(args.root / rel, threshold):
            rows.append((length, f"{rel.as_posix()}:{line}", name))
    rows.sort(key=lambda r: (-r[0], r[1]))
    for length, where, name in rows:
        print(f"{length:5d}  {where}  {name}")
    print(f"fn_lengths: {len(rows)} function(s) over {threshold} lines outside test code")
    if args.max is not None and any(length > args.max for length, _, _ in rows):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
