"""Config fields and their command lines: every config of the project (ppo.PPOConfig, the stage
configs of pipeline.py, the benchmarks') is a dataclass of ``option()`` fields, and every command
line is built from them (``config_parser``).

Imports nothing of the project.
"""
from __future__ import annotations

import argparse
import dataclasses
import typing
from dataclasses import field
from typing import Sequence

# --------------------------------------------------------------------------- configs
# Every config of the project (ppo.PPOConfig; the stage configs of pipeline.py; the learner and
# HASP benchmarks) is a dataclass of option() fields, and every command line is built from them
# (config_parser). A field's tags say what it is to a run, so that no list of names is kept
# by hand: ``keys``, the stages whose key (what their result depends on) holds it; ``runtime``, a
# field that says how a command runs or how much it evaluates, never compared with what a run
# recorded; ``before``, for a field added after runs were made, the value those runs had; ``ppo``
# (``hasp_ppo``), the ppo.PPOConfig setting the field feeds in the policies a stage trains (in HASP's
# high-level policy): ppo.config_of builds a stage's PPOConfig from these tags alone.


def option(default, help: str, group: str | None = None, *, keys: tuple[str, ...] = (), runtime: bool = False,
           **extra):
    """A config field: its default, its --help text, the --help group it is listed in, its tags
    (above), its limits (``minimum``, ``above``, ``maximum``, ``choices``, ``why``) and ``alone``: a
    function giving the value of the flag given without one."""
    return field(default=default, metadata={"help": help, "group": group, "keys": tuple(keys), "runtime": runtime,
                                            **extra})


def reused(config_cls, name: str, default=dataclasses.MISSING, **tags):
    """``config_cls``'s field ``name`` declared again in another config (a benchmark's), so that a
    setting is defined once: its help, --help group, limits and PPO tags, with this config's own
    ``default`` (else the same) and ``tags`` over them (a tag given as None is dropped). The stages
    whose keys hold it and its ``before`` are each config's own, never carried over."""
    source = next((f for f in dataclasses.fields(config_cls) if f.name == name), None)
    if source is None:
        raise TypeError(f"{config_cls.__name__} has no field {name!r} to reuse")
    metadata = {k: v for k, v in source.metadata.items() if k not in ("keys", "before")}
    metadata.update(keys=(), **tags)
    return field(default=source.default if default is dataclasses.MISSING else default,
                 metadata={k: v for k, v in metadata.items() if v is not None})


def key_fields(config_cls, stage: str) -> tuple[str, ...]:
    """The fields of ``config_cls`` in the key of ``stage``, in declaration order."""
    return tuple(f.name for f in dataclasses.fields(config_cls) if stage in f.metadata.get("keys", ()))


def runtime_fields(config_cls) -> frozenset[str]:
    """The fields of ``config_cls`` that say how a command runs, not what the run is."""
    return frozenset(f.name for f in dataclasses.fields(config_cls) if f.metadata.get("runtime"))


def later_values(config_cls) -> dict:
    """{field: the value runs made before it existed had}, for the fields added after runs were made."""
    return {f.name: f.metadata["before"] for f in dataclasses.fields(config_cls) if "before" in f.metadata}


# --------------------------------------------------------------------------- command line helpers


def config_parser(config_cls, description: str, parser: argparse.ArgumentParser | None = None,
                  only_given: bool = False, help_groups: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """An argparse parser with one ``--flag-name`` per field of the dataclass ``config_cls``
    (bools as --flag / --no-flag, Optional[x] as x), help from each field's metadata, grouped
    by its ``group`` metadata. ``only_given``: the parsed namespace holds only the flags given
    (so a preset such as --quick can fill in the rest without overriding them). ``help_groups``:
    --help lists only the flags of these groups (the others are still accepted)."""
    parser = parser or argparse.ArgumentParser(description=description)
    hints = typing.get_type_hints(config_cls)
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in dataclasses.fields(config_cls):
        kind = hints[f.name]
        args = typing.get_args(kind)
        if type(None) in args:  # Optional[x]
            kind = next(a for a in args if a is not type(None))
        group_name = f.metadata.get("group")
        shown = help_groups is None or group_name in help_groups
        target = parser if group_name is None or not shown else groups.setdefault(
            group_name, parser.add_argument_group(group_name))
        flag = "--" + f.name.replace("_", "-")
        extra = dict(choices=f.metadata["choices"]) if "choices" in f.metadata else {}
        if "alone" in f.metadata:  # the flag may be given without a value: then it is alone()'s
            extra.update(nargs="?", const=f.metadata["alone"]())
        default = argparse.SUPPRESS if only_given else f.default
        help_text = f.metadata.get("help", "")
        if "(default:" not in help_text:  # a help text may say what its default means in its own words
            help_text += f" (default: {f.default})"
        help_text = help_text if shown else argparse.SUPPRESS
        if kind is bool:
            target.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        else:
            metavar = None if "choices" in extra else kind.__name__.upper()
            target.add_argument(flag, type=kind, default=default, help=help_text, metavar=metavar, **extra)
    return parser


def parse_config(config_cls, argv: Sequence[str] | None, description: str = "", prog: str | None = None):
    """Parse ``argv`` into a ``config_cls`` instance (argparse exits with a message on bad flags);
    ``prog``: the command its usage line names (a subcommand's, e.g. ``hasp.py bench``)."""
    return config_cls(**vars(config_parser(config_cls, description, argparse.ArgumentParser(
        prog=prog, description=description)).parse_args(argv)))
