"""Command-line pieces the experiment and benchmark commands share: arguments and what they load.

Each ``add_*`` function adds one group of options to an ``argparse`` parser; defaults and
help texts are arguments where the commands differ.  :func:`sampler_config` and
:func:`load_model` turn parsed values into library objects.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

import jax

from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import probability_flow
from hgd_jax.nn import score_network as model_lib
from hgd_jax.sim.config import OverrideError, parse_override
from hgd_jax.train import checkpoint

SAMPLERS = ("paper", "small", "tiny")  # Langevin schedules, see sampler_config
SIMS = ("mjx", "reference")  # grasp checks: MJX batched, plain MuJoCo


# --------------------------------------------------------------------------- the grasp check


def sim_override(pair: str) -> tuple[str, object]:
    """argparse ``type=`` of ``--sim-set``: ``"min_mass=0"`` -> ``("min_mass", 0.0)``
    (:func:`hgd_jax.sim.config.parse_override`), its errors printed by argparse as they are."""
    try:
        return parse_override(pair)
    except OverrideError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_sim_set_argument(parser: argparse.ArgumentParser, recorded_in: str = "the result") -> None:
    """``--sim-set FIELD=VALUE ...`` (alias ``--set``): ``args.sim_set`` is a list of typed
    ``(field, value)`` pairs of :class:`hgd_jax.sim.SimConfig`; ``dict(args.sim_set)`` goes to
    :func:`hgd_jax.sim.default_config`."""
    parser.add_argument("--sim-set", "--set", dest="sim_set", nargs="*", type=sim_override, default=[],
                        metavar="FIELD=VALUE",
                        help="SimConfig overrides of the grasp check, e.g. min_mass=0 (no mass floor) "
                             f"or solver_iterations=4; recorded in {recorded_in}")


def add_sim_argument(parser: argparse.ArgumentParser, default: str | None,
                     help: str = "grasp check: MJX batched or plain MuJoCo") -> None:
    """``--sim {mjx,reference}``."""
    parser.add_argument("--sim", choices=SIMS, default=default, help=help)


# --------------------------------------------------------------------------- the sampler and the model


def add_sampler_argument(parser: argparse.ArgumentParser, default: str | None, choices=SAMPLERS,
                         help: str | None = None) -> None:
    """``--sampler`` (a schedule of :func:`sampler_config`)."""
    parser.add_argument("--sampler", choices=choices, default=default, help=help)


def sampler_config(name: str) -> sampler_lib.SamplerConfig:
    """The Langevin schedule called `name`: paper (70 levels x 2 steps + 50 refine steps),
    small (:func:`hgd_jax.diffusion.langevin.small_sampler_config`), tiny (3 x 1 + 2, smoke runs)."""
    if name == "paper":
        return sampler_lib.SamplerConfig()
    if name == "small":
        return sampler_lib.small_sampler_config()
    if name == "tiny":
        return sampler_lib.SamplerConfig(num_levels=3, steps_per_level=1, refine_steps=2)
    raise ValueError(f"unknown sampler schedule {name!r}; known: {', '.join(SAMPLERS)}")


def _number(text: str):
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text  # a name, e.g. solver=euler


def parse_schedule(spec: str):
    """``"kind[:key=value,...]"`` -> (SamplerConfig | FlowConfig, SamplerKnobs): ``paper`` (fixed),
    ``langevin:...`` (SamplerConfig fields) or ``flow:...`` (FlowConfig fields over
    :func:`hgd_jax.diffusion.probability_flow.default_config`); keys named like
    :class:`~hgd_jax.diffusion.langevin.SamplerKnobs` fields set knobs.  ValueError on a bad spec."""
    kind, _, rest = spec.partition(":")
    pairs = [p for p in rest.split(",") if p]
    cfg_kw, knob_kw = {}, {}
    for p in pairs:
        k, eq, v = p.partition("=")
        if not eq:
            raise ValueError(f"schedule {spec!r}: expected key=value, got {p!r}")
        (knob_kw if k in sampler_lib.SamplerKnobs._fields else cfg_kw)[k] = _number(v)
    if kind in ("paper", "langevin"):
        if kind == "paper" and cfg_kw:
            raise ValueError(f"schedule {spec!r}: 'paper' is fixed; use 'langevin:...' for another Langevin schedule")
        base, cls = sampler_lib.SamplerConfig(), sampler_lib.SamplerConfig
    elif kind == "flow":
        base, cls = probability_flow.default_config(), probability_flow.FlowConfig
    else:
        raise ValueError(f"schedule {spec!r}: kind must be paper, langevin or flow")
    fields = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(cfg_kw) - fields)
    if bad:
        raise ValueError(f"schedule {spec!r}: unknown keys {bad}; known: {sorted(fields)} "
                         f"and knobs {list(sampler_lib.SamplerKnobs._fields)}")
    return dataclasses.replace(base, **cfg_kw), sampler_lib.default_knobs(**knob_kw)


def add_params_arguments(parser: argparse.ArgumentParser,
                         help: str = "DiT checkpoint (.npz); default load_pretrained / untrained",
                         mlp_help: str | None = None) -> None:
    """``--params`` (the DiT checkpoint) and, when `mlp_help` is given, ``--params-mlp``."""
    parser.add_argument("--params", default=None, help=help)
    if mlp_help is not None:
        parser.add_argument("--params-mlp", default=None, help=mlp_help)


def load_model(path: str | None, backbone: str, small: bool, seed: int):
    """(params, ModelConfig, source) from a parameter file, the shipped checkpoint
    (``hgd_jax.load_pretrained(backbone)``, or ``backbone + "-small"`` when ``small``), or a
    fresh untrained model (with a loud warning on stderr)."""
    if path:
        params, cfg, _ = checkpoint.load_params(path)
        return params, cfg, path
    import hgd_jax
    loader = getattr(hgd_jax, "load_pretrained", None)
    name = f"{backbone}-small" if small else backbone
    if loader is not None:
        try:
            out = loader(name)
            return out[0], out[1], f"hgd_jax.load_pretrained({name!r})"
        except Exception as e:  # noqa: BLE001 - no shipped checkpoint: fall back loudly below
            print(f"note: hgd_jax.load_pretrained({name!r}) unavailable: {e}", file=sys.stderr)
    cfg = model_lib.small_config(backbone=backbone) if small else model_lib.ModelConfig(backbone=backbone)
    bar = "!" * 78
    print(f"{bar}\n!! WARNING: no checkpoint for the {backbone} model: using an UNTRAINED model.\n"
          f"!! Numbers are meaningless; pass --params{'-mlp' if backbone == 'mlp' else ''} PATH.\n{bar}",
          file=sys.stderr)
    return model_lib.init(jax.random.PRNGKey(seed), cfg), cfg, "untrained"


# --------------------------------------------------------------------------- demo sets, clouds, outputs


def add_demo_set_arguments(parser: argparse.ArgumentParser, demos_default: str | None,
                           demos_help: str = "demo-set dir (written if missing)",
                           objects_per_category: int | None = 1, objects_help: str | None = None,
                           categories_help: str | None = None, tasks_help: str | None = None) -> None:
    """``--demos``, ``--objects-per-category``, ``--demo-seed``, ``--max-demos`` and, when their
    help is given, ``--categories`` / ``--tasks`` (comma-separated subsets)."""
    parser.add_argument("--demos", default=demos_default, help=demos_help)
    parser.add_argument("--objects-per-category", type=int, default=objects_per_category, help=objects_help)
    if categories_help is not None:
        parser.add_argument("--categories", default=None, help=categories_help)
    if tasks_help is not None:
        parser.add_argument("--tasks", default=None, help=tasks_help)
    parser.add_argument("--demo-seed", type=int, default=0)
    parser.add_argument("--max-demos", type=int, default=None, help="use only the first N demonstrations")


def add_cloud_and_seed_arguments(parser: argparse.ArgumentParser) -> None:
    """``--num-points`` (object cloud size, default 1024) and ``--seed`` (default 0)."""
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)


def add_output_arguments(parser: argparse.ArgumentParser, out_default: str | None, out_help: str | None = None,
                         report_help: str | None = None, quiet: bool = True) -> None:
    """``--out`` (the JSON result; required when `out_default` is None), ``--report`` (markdown)
    and ``--quiet``."""
    if out_default is None:
        parser.add_argument("--out", required=True, help=out_help)
    else:
        parser.add_argument("--out", default=out_default, help=out_help)
    parser.add_argument("--report", default=None, help=report_help)
    if quiet:
        parser.add_argument("--quiet", action="store_true")
