#!/usr/bin/env python3
"""House rule: no function of the product (common, gcode, printer, inspect, daemon, sim) over 150 lines.

A function is a brace block at namespace scope (or a member function defined inside a class at namespace scope)
whose opening line looks like a definition. Lambdas count towards the function that holds them. Prints every
function over the limit and exits 1 if there is one; `--top N` lists the N longest.
"""
import re
import subprocess
import sys

LIMIT = 150
PRODUCT = ("common/", "gcode/", "printer/", "inspect/", "daemon/", "sim/")


def strip(text):
    """Removes comments, string and character literals, keeping line breaks."""
    out = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out.append("\n" * text.count("\n", i, j))
            i = j
        elif text.startswith('R"', i):
            m = re.match(r'R"([^(]*)\(', text[i:])
            end = text.find(")" + m.group(1) + '"', i) if m else -1
            j = n if end < 0 else end + len(m.group(1)) + 2
            out.append("\n" * text.count("\n", i, j))
            i = j
        elif c in "\"'":
            j = i + 1
            while j < n and text[j] != c:
                j += 2 if text[j] == "\\" else 1
            out.append(c + c)
            i = j + 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def functions(path):
    text = strip(open(path, encoding="utf-8").read())
    lines = text.split("\n")
    # Scope stack: each entry is (kind, name, start line).
    stack = []
    result = []
    line_no = 1
    header = ""
    for c in text:
        if c == "\n":
            line_no += 1
        if c == "{":
            h = header.strip()
            inside_function = any(kind == "function" for kind, _, _ in stack)
            if inside_function:
                kind = "block"
            elif re.search(r"\b(namespace|class|struct|union|enum)\b[^()]*$", h) or h.endswith("extern \"\""):
                kind = "scope"
            elif re.search(r"\)\s*(const|override|noexcept|final|mutable|->[^{;]*|:[^;]*)*\s*$", h, re.S):
                kind = "function"
            else:
                kind = "block"
            name = re.sub(r"\s+", " ", h.split("\n")[-1])[:100] if kind == "function" else ""
            if kind == "function":
                # the name is on the line with the parameter list's opening parenthesis
                m = re.search(r"([\w:~<>]+)\s*\(", h)
                name = m.group(1) if m else name
            stack.append((kind, name, line_no))
            header = ""
        elif c == "}":
            if stack:
                kind, name, start = stack.pop()
                if kind == "function" and not any(k == "function" for k, _, _ in stack):
                    result.append((line_no - start + 1, name, start))
            header = ""
        elif c == ";":
            header = ""
        else:
            header += c
    return result


def main():
    top = 0
    if len(sys.argv) == 3 and sys.argv[1] == "--top":
        top = int(sys.argv[2])
    files = subprocess.run(["git", "ls-files", "*.cc", "*.h"], capture_output=True, text=True, check=True).stdout.split()
    found = []
    for path in files:
        if path.startswith(PRODUCT):
            found += [(length, name, path, start) for length, name, start in functions(path)]
    found.sort(reverse=True)
    if top:
        for length, name, path, start in found[:top]:
            print(f"{length:5d}  {path}:{start}  {name}")
        return 0
    over = [f for f in found if f[0] > LIMIT]
    for length, name, path, start in over:
        print(f"{path}:{start}: {name} is {length} lines (the limit is {LIMIT})")
    if over:
        return 1
    print(f"function length: {len(found)} functions, none over {LIMIT} lines (longest {found[0][0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
