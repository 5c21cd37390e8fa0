"""Several data sets in one training run, from a config file: the `[[sources]]` whose pairs
together are the training set, and the `[[heldout]]` sets that the learning curve measures
(gave.curve). A table holds DataConfig's options, or `spacings = [a, b, ...]` for one set a
spacing, and a held-out table may hold its `name`. What a table leaves out comes from the
file's top-level data options (one `frames` or `skip_invalid` for all), and the command
line's data flags override every table, as flags override a file everywhere. Each set is
checked as one DataConfig is, its errors naming the file and the table (`sources[1]`)."""

import os
from dataclasses import fields

from .config import DATA_FIELDS, ConfigError, DataConfig, check_data, check_used, check_value, merge

TABLES = ("sources", "heldout")
# Options of the whole run, not of a table: a batch stacks pairs of one size, and the
# curve measures the model at the size it trains at.
RUN_WIDE = ("size",)
_SPACING = next(f for f in fields(DataConfig) if f.name == "spacing")


def _tables(value, key, path):
    if not isinstance(value, list) or not value or not all(isinstance(t, dict) for t in value):
        raise ConfigError(f"{path}: {key!r} must be a list of tables ([[{key}]] in TOML, a list of mappings in "
                          f"YAML), got {str(value)[:80]}")
    return value


def _expand(table, key, where):
    """(the table's name or None, its tables with one spacing each)."""
    table = {str(k).replace("-", "_"): v for k, v in table.items()}
    known = set(DATA_FIELDS) - set(RUN_WIDE) | {"spacings"} | ({"name"} if key == "heldout" else set())
    for name in table:
        if name in RUN_WIDE:
            raise ConfigError(f"{where}: option {name!r} is the run's, one for every table (a batch holds pairs of "
                              f"one {name}): set it at the top level of the file or by --{name}")
        if name not in known:
            raise ConfigError(f"{where}: unknown option {name!r}; known: {sorted(known)}")
    name = table.pop("name", None)
    if name is not None and not (isinstance(name, str) and name.strip()):
        raise ConfigError(f"{where}: option 'name' must be text, got {name!r}")
    spacings = table.pop("spacings", None)
    if spacings is None:
        return name, [table]
    if "spacing" in table:
        raise ConfigError(f"{where}: give 'spacing' or 'spacings', not both")
    if not isinstance(spacings, list) or not spacings:
        raise ConfigError(f"{where}: option 'spacings' must be a list of spacings such as [1, 2, 4], got {spacings!r}")
    for spacing in spacings:
        problem = check_value(_SPACING, spacing)
        if problem:
            raise ConfigError(f"{where}: option 'spacings': each {problem}")
    if len(set(spacings)) < len(spacings):
        raise ConfigError(f"{where}: option 'spacings' lists a spacing twice: {spacings}")
    return name, [dict(table, spacing=s) for s in spacings]


def heldout_name(name, data):
    """A held-out set's name in curve.csv: the table's name (default: its root folder's) and,
    for a recorded sequence, @spacing."""
    if data.dataset == "synthetic":
        return name or f"synthetic-{data.split}"
    return f"{name or os.path.basename(os.path.normpath(data.root))}@{data.spacing}"


def sets_from_file(tables, file_data, flags, path):
    """{"sources": [DataConfig], "heldout": {name: DataConfig}} of a config file's tables
    (`tables`: {key: the file's value}), over its top-level data options `file_data` and
    under the command line's `flags` (both {name: value}; other options are ignored)."""
    file_data = {k: v for k, v in file_data.items() if k.replace("-", "_") in DATA_FIELDS}
    flags = {k: v for k, v in flags.items() if k.replace("-", "_") in DATA_FIELDS}
    top = merge(DataConfig(), file_data, path)
    out = {}
    for key, value in tables.items():
        sets = [] if key == "sources" else {}
        for i, raw in enumerate(_tables(value, key, path)):
            where = f"{path}, {key}[{i}]"
            name, expanded = _expand(raw, key, where)
            for table in expanded:
                data = merge(merge(top, table, where), flags, "command line")
                check_data(data, where)
                check_used(data, {**file_data, **table, **flags}, DataConfig(), where)
                if key == "sources":
                    sets.append(data)
                    continue
                label = heldout_name(name, data)
                if label in sets:
                    raise ConfigError(f"{where}: a second held-out set named {label!r}: give the tables names of "
                                      f"their own (name = \"...\")")
                sets[label] = data
        out[key] = sets
    return out


def sets_from_checkpoint(values, source):
    """The sources and held-out sets a checkpoint's config recorded (resolved DataConfigs as
    dicts); absent in checkpoints of runs without them."""
    out = {}
    sources, heldout = values.get("sources", []), values.get("heldout", {})
    if not isinstance(sources, list) or not isinstance(heldout, dict):
        raise ConfigError(f"{source}: 'sources' must be a list and 'heldout' a mapping")
    out["sources"] = [check_data(merge(DataConfig(), _mapping(d, source), f"{source}, sources[{i}]"))
                      for i, d in enumerate(sources)]
    out["heldout"] = {str(name): check_data(merge(DataConfig(), _mapping(d, source), f"{source}, heldout {name!r}"))
                      for name, d in heldout.items()}
    return out


def _mapping(value, source):
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: a data set is recorded as {type(value).__name__}, not a mapping of options")
    return value


def difference(key, given, saved):
    """What first tells the given sets under `key` from a checkpoint's, in words; None when
    they are the same."""
    if given == saved:
        return None
    if key == "sources":
        if len(given) != len(saved):
            return f"{len(given)} sources, the checkpoint's {len(saved)}"
        i = next(i for i, (a, b) in enumerate(zip(given, saved)) if a != b)
        return f"sources[{i}]: {_apart(given[i], saved[i])}"
    if list(given) != list(saved):
        return f"held-out sets {list(given)}, the checkpoint's {list(saved)}"
    name = next(n for n in given if given[n] != saved[n])
    return f"held-out set {name!r}: {_apart(given[name], saved[name])}"


def _apart(a, b):
    return ", ".join(f"{f.name} {getattr(a, f.name)!r} (the checkpoint's {getattr(b, f.name)!r})"
                     for f in fields(DataConfig) if getattr(a, f.name) != getattr(b, f.name))
