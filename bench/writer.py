"""The one writer of bench's tables (stem.md, stem.json and the table's line in
system.txt), and what it refuses: a run that measured nothing, and, unless asked
(--replace), a run that would replace a table measuring more than it did (rows it lacks,
or other settings: configs, sizes, checkpoint). A run that measured a superset of the
table's rows with the same settings replaces it, as a rerun should."""

import json
import os
import sys

# Top-level entries of a result that say how it was run (compared whole), and those that
# are neither measurements nor settings ("ceilings": op tables from before floors_<device>).
SETTINGS = ("configs", "plan", "checkpoint", "frames", "size", "model", "batch_size", "workers", "pairs")
NOT_MEASURED = ("system", "baseline", "warmup", "repeat", "ceilings", "floors", "headline")


class RefusedWrite(Exception):
    """A table that must not be written; the message says why and what to pass."""


def _row_name(row):
    """What a row measured: its text fields and whole-number settings (config, backend,
    size, B, ...), not its measurements (times, bytes, rates)."""
    return tuple(sorted(f"{k}={v}" for k, v in row.items()
                        if isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool)
                                                  and not k.endswith("bytes"))))


def measured(result):
    """The names of what a result measured: each row of its tables (lists of dicts), by
    its table and _row_name, and each other number, by its key path."""
    names = set()

    def walk(value, path):
        if isinstance(value, dict):
            for k, v in value.items():
                if path or k not in SETTINGS + NOT_MEASURED:
                    walk(v, path + (str(k),))
        elif isinstance(value, list) and value and all(isinstance(r, dict) for r in value):
            names.update(("/".join(path),) + _row_name(r) for r in value)
        elif (isinstance(value, (int, float)) and not isinstance(value, bool)) or (isinstance(value, list) and value):
            names.add(("/".join(path),))

    walk(result, ())
    return names


def check(path_json, result, replace=False):
    """Raises RefusedWrite when `result` must not be written over `path_json`."""
    new = measured(result)
    if not new:
        raise RefusedWrite(f"this run measured nothing (no rows): nothing written to {path_json}; check the "
                           f"options that choose what is measured (--configs, --backends)")
    if replace or not os.path.exists(path_json):
        return
    try:
        with open(path_json, encoding="utf-8") as f:
            old = json.load(f)
    except (OSError, ValueError) as e:
        raise RefusedWrite(f"{path_json} exists but does not read as a results table ({e}): pass --replace to "
                           f"replace it, or --out elsewhere") from None
    if not isinstance(old, dict):
        return
    changed = [k for k in SETTINGS if k in old and old[k] != result.get(k)]
    if changed:
        raise RefusedWrite(f"{path_json} holds a table of other settings ({', '.join(changed)} differ): pass "
                           f"--replace to replace it, or --out elsewhere")
    lost = sorted(measured(old) - new)
    if lost:
        example = "; ".join(" ".join(name) for name in lost[:3])
        raise RefusedWrite(f"{path_json} holds {len(lost)} rows this run did not measure (e.g. {example}): pass "
                           f"--replace to replace it with fewer, or --out elsewhere")


def write(out, stem, markdown, result, replace=False):
    """stem.md and stem.json in `out`, and the table's line in its system.txt; check()
    first."""
    from . import system

    path = os.path.join(out, stem)
    check(path + ".json", result, replace)
    os.makedirs(out, exist_ok=True)
    for suffix, write_to in ((".md", lambda f: f.write(markdown)), (".json", lambda f: json.dump(result, f, indent=2))):
        tmp = f"{path}{suffix}.tmp-{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            write_to(f)
        os.replace(tmp, path + suffix)
    if "system" in result:
        system.write_text(out, result["system"], stem)
    print(f"[bench] wrote {path}.md and {path}.json", file=sys.stderr)
