#!/usr/bin/env python3
"""Lists the functions of Rust sources longer than a limit, outside tests.

    scripts/long-functions.py [--limit 120] [DIR ...]   (default: runtime)

A function's length is its lines from `fn` to its closing brace; test
modules (`#[cfg(test)] mod ...`) are left out. Braces inside strings, chars
and comments are skipped, so the count is that of the code as written.
"""
import argparse
import pathlib
import re

FN = re.compile(r"^\s*(?:pub(?:\([^)]*\))?\s+)?(?:const\s+|async\s+|unsafe\s+|extern\s+\"C\"\s+)*fn\s+(\w+)")


def code_only(text):
    """The text with strings, chars and comments blanked (newlines kept)."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out.append(" " * (j - i))
            i = j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == '"' or text.startswith('r"', i) or text.startswith("r#", i):
            m = re.match(r'r(#*)"', text[i:])
            if m:
                end = '"' + m.group(1)
                j = text.find(end, i + len(m.group(0)))
                j = n if j < 0 else j + len(end)
            else:
                j = i + 1
                while j < n and text[j] != '"':
                    j += 2 if text[j] == "\\" else 1
                j += 1
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == "'" and re.match(r"'(\\.|[^\\'])'", text[i:i + 4] + "    "):
            m = re.match(r"'(\\[^']*|[^\\'])'", text[i:])
            j = i + (len(m.group(0)) if m else 1)
            out.append(" " * (j - i))
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def functions(path):
    lines = code_only(path.read_text()).split("\n")
    skip_depth, depth, pending_test = None, 0, False
    open_fns = []  # (name, start line, depth at its body)
    for no, line in enumerate(lines, 1):
        if skip_depth is None:
            if "#[cfg(test)]" in line:
                pending_test = True
            elif pending_test and re.match(r"^\s*(pub(\([^)]*\))?\s+)?mod\s", line):
                skip_depth = depth
                pending_test = False
            elif line.strip() and not line.strip().startswith("#["):
                pending_test = False
            m = FN.match(line)
            if m and skip_depth is None:
                open_fns.append([m.group(1), no, None])
        for ch in line:
            if ch == "{":
                depth += 1
                for f in open_fns:
                    if f[2] is None:
                        f[2] = depth
                        break
            elif ch == "}":
                for f in [f for f in open_fns if f[2] == depth]:
                    open_fns.remove(f)
                    if skip_depth is None:
                        yield f[0], f[1], no - f[1] + 1
                depth -= 1
                if skip_depth is not None and depth == skip_depth:
                    skip_depth = None
            elif ch == ";":
                # A declaration without a body (a trait's).
                open_fns[:] = [f for f in open_fns if f[2] is not None]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=120)
    ap.add_argument("dirs", nargs="*", default=["runtime"])
    a = ap.parse_args()
    found = []
    for d in a.dirs:
        for p in sorted(pathlib.Path(d).rglob("*.rs")):
            if "target" in p.parts or "tests" in p.parts[1:2]:
                continue
            found += [(n, str(p), line, name) for name, line, n in functions(p) if n > a.limit]
    for n, p, line, name in sorted(found, reverse=True):
        print(f"{n:5} {p}:{line} {name}")


if __name__ == "__main__":
    main()
