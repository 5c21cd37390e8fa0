"""A test run's summary as a table (python -m bench.junit RUN.xml --out RUN.md): passed,
failed, skipped and errors per test file from pytest's --junitxml, the failures by name
and the skips grouped by reason. bench/gpu.sh writes the CUDA tests' table with it."""

import argparse
import collections
import os
import xml.etree.ElementTree as ET

import torch

from . import system


def summarise(path):
    """{file: Counter(outcome)}, [(test, message)] of failures, Counter(skip reason)."""
    per_file, failures, skips = collections.defaultdict(collections.Counter), [], collections.Counter()
    for case in ET.parse(path).getroot().iter("testcase"):
        where = case.get("classname", "").split(".")
        name = (where[1] if len(where) > 1 else where[0]) + ".py"
        outcome = "passed"
        for child in case:
            if child.tag in ("failure", "error"):
                outcome = "failed" if child.tag == "failure" else "errors"
                failures.append((f"{name}::{case.get('name')}", (child.get("message") or "")[:200]))
            elif child.tag == "skipped":
                outcome = "skipped"
                skips[(child.get("message") or "").strip()[:160]] += 1
        per_file[name][outcome] += 1
    return per_file, failures, skips


def markdown(path, commit=None, device=None):
    per_file, failures, skips = summarise(path)
    head = "# CUDA tests" + (f" at {commit}" if commit else "")
    lines = [head, ""]
    if device is not None:
        lines += [system.markdown_header(system.describe(device)), ""]
    lines += ["`BILATERAL_SLICE_REQUIRE=native python -m pytest -q tests -k \"(cuda or nonfinite) and not on_host\"` (the host simulation of the kernels runs in CI)", "",
              "| file | passed | failed | errors | skipped |", "|---|---|---|---|---|"]
    total = collections.Counter()
    for name in sorted(per_file):
        c = per_file[name]
        total.update(c)
        lines.append(f"| {name} | {c['passed']} | {c['failed']} | {c['errors']} | {c['skipped']} |")
    lines.append(f"| all | {total['passed']} | {total['failed']} | {total['errors']} | {total['skipped']} |")
    if failures:
        lines += ["", "Failures:", ""] + [f"- `{t}`: {m}" for t, m in failures]
    if skips:
        lines += ["", "| skipped because | tests |", "|---|---|"] + [f"| {r} | {n} |" for r, n in skips.most_common()]
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(prog="python -m bench.junit", description=__doc__)
    p.add_argument("xml", help="pytest's --junitxml file")
    p.add_argument("--out", required=True, help="where the Markdown table goes")
    p.add_argument("--commit", default=None, help="the commit tested, for the title")
    args = p.parse_args()
    if not os.path.isfile(args.xml):
        raise SystemExit(f"bench.junit: no file {args.xml}")
    device = torch.device("cuda") if torch.cuda.is_available() else None
    text = markdown(args.xml, args.commit, device)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
