"""``lmtcfe``: the command line.

    lmtcfe explain [pendulum|docking|synthetic] [--states N] [--mode change|contrast|target]
                   [--min-change D ...] [--support leaf|data] [--target Y ...]
                   [--view xy|theta] [--feasibility auto|none|circle] [--immutable-obstacle]
                   [--config FILE]
                   [--set KEY=VALUE ...] [--out DIR]

Explains many states of an application in one call of :func:`lmtcfe_jax.explain`,
verifies every counterfactual with the black box, prints a summary (states/s, statuses,
validity, fidelity gap, mean |Δx| per feature, share feasible) and a few explanations in
words, and writes ``results.npz`` (every array), ``summary.json`` and, for the pendulum,
``figure.png`` to ``--out``.

Applications (:mod:`lmtcfe_jax.apps`):

* ``pendulum`` (default): the shipped PPO policy of Pendulum-v1 and its 220-leaf surrogate
  in view ``xy`` (cos θ, sin θ, θ̇) or ``theta`` (θ, θ̇), on-policy states; settings in the
  ``explain:`` section of ``configs/pendulum.yaml``;
* ``docking``: the shipped PPO docking policy (8 observations -> 5 thruster commands) and
  its 312-leaf surrogate, on-policy states; every counterfactual checked for a consistent
  pose (``--immutable-obstacle`` keeps d_obs, psi_obs); Fig. 3-style change tables
  (``explanations.md``/``.csv``) and a harbour figure; ``explain:`` section of
  ``configs/docking.yaml``;
* ``synthetic``: a built-in smooth black box and a tree fitted to it
  (``configs/synthetic.yaml``).

Settings come from the application's defaults, then ``--config FILE``, then the options
(``--set KEY=VALUE`` for any setting, the value read as YAML). An unknown key or a value
of the wrong type is an error naming it.

Every setting, file and the output folder are checked before the rollout and the
explanation start; an error is one line on stderr and exit status 2 (``--debug`` shows
the traceback of an unexpected one). A run writes its outputs as one set
(:func:`lmtcfe_jax.files.output_set`): an interrupted or failed run leaves the previous
run's results as they were.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from lmtcfe_jax import apps
from lmtcfe_jax.apps import ConfigError
from lmtcfe_jax.files import output_set

# Options of ``lmtcfe explain`` and the setting each one sets.
_OPTIONS = ("states", "mode", "min_change", "support", "target", "view", "feasibility", "immutable_obstacle",
            "num_explanations", "candidates", "alpha", "beta", "sparsity", "seed", "examples", "out")
# What a run writes into --out: one set, so a run removes the files of the set it does not
# write (a figure of the previous run beside new results would belong to another run).
OUTPUT_FILES = ("results.npz", "summary.json", "figure.png", "explanations.csv", "explanations.md")
# Calls timed after the first: a 2-core machine shared with others runs one call up to 20%
# slower or faster than the next, so states/s are the median call's.
TIMED_CALLS = 3


def load_config(path: str | None, defaults: dict, sections: tuple[str, ...] | None = None) -> dict:
    """``defaults`` updated from the YAML mapping in ``path``; unknown keys are an error.

    With ``sections`` (the pendulum's file layout), a file holding an ``explain:`` section
    gives its settings from there, and its other top-level keys must be among
    ``sections`` (they belong to the training and fitting scripts); a file without one
    is read as a mapping of settings."""
    config = dict(defaults)
    if path is None:
        return config
    try:
        with open(path, encoding="utf-8") as fh:
            loaded = yaml.safe_load(fh) or {}
    except OSError as err:
        raise SystemExit(f"error: cannot read config {path}: {err.strerror or err}")
    except UnicodeDecodeError as err:
        raise SystemExit(f"error: {path} is not UTF-8 text ({err.reason} at byte {err.start})")
    except yaml.YAMLError as err:
        raise SystemExit(f"error: {path} is not valid YAML: {err}")
    if not isinstance(loaded, dict):
        raise SystemExit(f"error: {path} must hold a mapping of settings, got {type(loaded).__name__}")
    where = path
    if sections is not None and "explain" in loaded:
        unknown = sorted(set(loaded) - set(sections))
        if unknown:
            raise SystemExit(f"error: unknown top-level keys {unknown} in {path}; "
                             f"known sections: {list(sections)}")
        loaded, where = loaded["explain"] or {}, f"{path} (section explain)"
        if not isinstance(loaded, dict):
            raise SystemExit(f"error: the explain section of {path} must be a mapping of "
                             f"settings, got {type(loaded).__name__}")
    unknown = sorted(set(loaded) - set(defaults))
    if unknown:
        raise SystemExit(f"error: unknown keys {unknown} in {where}; known keys: {sorted(defaults)}")
    config.update(loaded)
    return config


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lmtcfe", description="Counterfactual explanations through linear model trees.")
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser(
        "explain", help="explain many states of an application in one call",
        description="Explain many states in one call, verify every counterfactual with the "
                    "black box, print a summary and write results.npz, summary.json "
                    "(and figure.png) to --out.")
    ex.add_argument("application", nargs="?", default=apps.DEFAULT_APPLICATION,
                    choices=sorted(apps.APPLICATIONS),
                    help=f"default {apps.DEFAULT_APPLICATION}")
    ex.add_argument("--config", help="YAML file of settings (configs/pendulum.yaml: its "
                                     "explain: section; configs/synthetic.yaml)")
    ex.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any setting, the value read as YAML (repeatable)")
    ex.add_argument("--states", type=int, help="number of states explained")
    ex.add_argument("--mode", choices=list(apps.MODES),
                    help="change: the smallest change of state after which the controller acts "
                         "differently by at least --min-change (the default); contrast: the paper's "
                         "'what if' objective; target: 'why not Y'")
    ex.add_argument("--min-change", dest="min_change", type=float, nargs="+", metavar="D",
                    help="change mode: the least change of the output(s), in their units "
                         "(one number, or one per output)")
    ex.add_argument("--support", choices=["leaf", "data"],
                    help="data: counterfactuals only where the surrogate saw fitting data")
    ex.add_argument("--target", type=float, nargs="+",
                    help="target outputs Y (target mode); pendulum default: each state's own "
                         "torque + target_shift; docking (5 numbers: F_bow N, F_port N, "
                         "alpha_port rad, F_stbd N, alpha_stbd rad) default: each state's own "
                         "command with action target_action (0: F_bow) + target_shift (5 N)")
    ex.add_argument("--view", choices=["xy", "theta"], help="pendulum feature view")
    ex.add_argument("--feasibility", choices=["auto", "none", "circle"],
                    help="pendulum: keep counterfactuals on the unit circle (auto: circle in xy)")
    ex.add_argument("--immutable-obstacle", dest="immutable_obstacle", action="store_true",
                    default=None, help="docking: keep d_obs and psi_obs unchanged")
    ex.add_argument("--num-explanations", type=int, dest="num_explanations")
    ex.add_argument("--candidates", help="'all' or a number of leaves")
    ex.add_argument("--alpha", type=float)
    ex.add_argument("--beta", type=float)
    ex.add_argument("--sparsity", type=float)
    ex.add_argument("--seed", type=int)
    ex.add_argument("--examples", type=int, help="explanations printed in words")
    ex.add_argument("--out", help="directory for results.npz, summary.json and figure.png "
                                  "('none': write nothing)")
    progress = ex.add_mutually_exclusive_group()
    progress.add_argument("--progress", dest="progress", action="store_true", default=None,
                          help="show a progress bar (default: when stderr is a terminal)")
    progress.add_argument("--no-progress", dest="progress", action="store_false")
    ex.add_argument("--debug", action="store_true",
                    help="show the traceback of an unexpected error (else one line)")
    return parser


def build_config(args, app: apps.Application) -> dict:
    """The settings of ``app``: defaults, then ``--config``, then ``--set``, then options."""
    config = load_config(args.config, app.defaults, app.file_sections)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: --set expects KEY=VALUE, got {item!r}")
        if key not in app.defaults:
            raise SystemExit(f"error: unknown key {key!r} in --set; known keys of "
                             f"{app.name}: {sorted(app.defaults)}")
        try:
            config[key] = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise SystemExit(f"error: --set {key}: the value is not valid YAML: {err}")
    for key in _OPTIONS:
        value = getattr(args, key)
        if value is None:
            continue
        if key not in app.defaults:
            raise SystemExit(f"error: --{key.replace('_', '-')} is not a setting of {app.name}")
        config[key] = value
    return config


class _Progress:
    """A tqdm bar over the job's stages on stderr (shown on a terminal or with --progress)."""

    def __init__(self, stages: int, enabled: bool | None):
        from tqdm.auto import tqdm
        self.bar = tqdm(total=stages, disable=None if enabled is None else not enabled,
                        file=sys.stderr, leave=False, bar_format="{l_bar}{bar}| {elapsed} {postfix}",
                        dynamic_ncols=True)

    def stage(self, text: str) -> None:
        self.bar.set_description_str(text[:60])
        self.bar.refresh()

    def done(self) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def main(argv=None) -> int:
    """``lmtcfe`` with the arguments ``argv``. Every error is a SystemExit with a one-line
    message (unexpected ones too, unless ``--debug``); :func:`console_main` prints it and
    exits 2."""
    args = _parser().parse_args(argv)
    app = apps.get(args.application)
    try:
        config = build_config(args, app)
        out = output_folder(apps.check_common(config)["out"], config)
        progress = _Progress(4, args.progress)
        try:
            if out is None:
                return _run(app, config, progress, None)
            with output_set(out, OUTPUT_FILES) as staging:
                code = _run(app, config, progress, str(staging))
            print("wrote " + ", ".join(sorted(p.name for p in Path(out).iterdir() if p.name in OUTPUT_FILES))
                  + f" to {out}")
            return code
        finally:
            progress.close()
    except ConfigError as err:   # its message starts with the setting's name
        raise SystemExit(f"error: {err}") from None
    except OSError as err:   # a file or folder that cannot be read or written
        if args.debug:
            raise
        raise SystemExit(f"error: {err.strerror}: {err.filename}" if err.strerror and err.filename
                         else f"error: {_one_line(err)}") from None
    except Exception as err:
        if args.debug:
            raise
        raise SystemExit(f"error: {_one_line(err)}") from None


def _one_line(err: Exception) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if not isinstance(err, (ValueError, TypeError)) else text


def output_folder(template: str | None, config: dict) -> str | None:
    """The output folder: ``--out`` with its placeholders (``{view}``, ``{mode}``, any
    setting that is a string or a number) filled in from ``config``; None for none."""
    if template is None:
        return None
    fields = {k: v for k, v in config.items() if isinstance(v, (str, int, float)) and not isinstance(v, bool)}
    try:
        return template.format(**fields)
    except KeyError as err:
        raise ConfigError(f"out: unknown placeholder {{{err.args[0]}}} in {template!r}; "
                          f"known: {', '.join('{' + k + '}' for k in sorted(fields))}") from None
    except (ValueError, IndexError) as err:
        raise ConfigError(f"out: {template!r} is not a valid folder template ({err}); "
                          f"write braces as {{{{ and }}}}") from None


def _run(app, config: dict, progress: _Progress, out: str | None) -> int:
    """The job of ``app``: prepare it, explain its states once (compiling) and then
    :data:`TIMED_CALLS` times, timed (states/s of the median call), print the summary and
    write the outputs into the folder ``out`` (None: nowhere)."""
    from lmtcfe_jax.explain import Status, explain
    from lmtcfe_jax.report import describe, format_summary, summarise
    import jax

    progress.stage(f"{app.name}: preparing")
    job = app.prepare(config, progress=lambda text: print(text, flush=True))
    progress.done()
    print(job.title)
    if job.fidelity is not None:
        print(f"surrogate: {job.tree.num_leaves} leaves; {job.fidelity}")
    c = apps.check_common(config)
    kwargs = job.explain_kwargs
    devices = len(jax.local_devices())
    print(f"explaining {len(job.states)} states ({kwargs['mode']} mode, "
          f"candidates={kwargs['candidates']}) on {devices} {jax.default_backend()} device(s) ...", flush=True)
    progress.stage("compiling + first explain call")
    start = time.perf_counter()
    result = jax.block_until_ready(explain(job.tree, job.states, **kwargs))
    first_call = time.perf_counter() - start
    progress.done()
    progress.stage(f"explain ({TIMED_CALLS} timed calls)")
    timed = []
    for _ in range(TIMED_CALLS):
        start = time.perf_counter()
        result = jax.block_until_ready(explain(job.tree, job.states, **kwargs))
        timed.append(time.perf_counter() - start)
    elapsed = float(np.median(timed))
    progress.done()

    summary = summarise(result, elapsed, first_call, feature_names=job.feature_names,
                        feature_units=job.feature_units, output_names=job.output_names,
                        output_units=job.output_units, feature_scale=np.asarray(job.tree.feature_scale))
    summary = {"application": app.name, "mode": kwargs["mode"], "devices": devices, **summary,
               "timed_calls_s": [round(t, 4) for t in timed]}
    if job.summary_extra is not None:
        summary.update(job.summary_extra(result))
    if job.fidelity is not None:
        summary["fidelity"] = job.fidelity.to_dict()
    summary["settings"] = {k: v for k, v in config.items()}
    print(format_summary(summary))
    ok = np.flatnonzero(np.asarray(result.status) == Status.OK)
    if c["examples"] and ok.size:
        print("explanations:")
        pick = _example_states(np.asarray(result.states), ok, c["examples"])
        for i in pick:
            if job.tables is not None:
                from lmtcfe_jax.report import change_rows, format_change_table, table_title
                rows = change_rows(result, int(i), feature_names=job.feature_names,
                                   feature_units=job.feature_units,
                                   output_names=job.output_names, output_units=job.output_units)
                print("\n".join("  " + line for line in
                                format_change_table(rows, title=table_title(result, int(i))).splitlines()))
                continue
            print("  " + describe(result, int(i), feature_names=job.feature_names,
                                  feature_units=job.feature_units,
                                  output_names=job.output_phrases or job.output_names,
                                  output_units=job.output_units))
    progress.stage("writing results")
    if out is not None:
        arrays = job.arrays_extra(result) if job.arrays_extra is not None else {}
        write_results(out, result, summary, arrays)
        if job.tables is not None:
            job.tables(result, out)
        if job.figure is not None:
            job.figure(result, os.path.join(out, "figure.png"))
    progress.done()
    return 0


def _example_states(states, ok, num: int):
    """Up to ``num`` of the OK states, distinct (rounded to 2 decimals) and spread over
    the first feature: on-policy states repeat (a balanced pendulum sits still)."""
    _, first = np.unique(states[ok].round(2), axis=0, return_index=True)
    distinct = ok[np.sort(first)]
    distinct = distinct[np.argsort(states[distinct, 0], kind="stable")]
    return distinct[np.unique(np.linspace(0, distinct.size - 1, min(num, distinct.size)).round().astype(int))]


def write_results(out_dir: str, result, summary: dict, extra_arrays: dict | None = None) -> None:
    """results.npz with every array of the Explanation (and ``extra_arrays``), and summary.json."""
    os.makedirs(out_dir, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in vars(result).items() if v is not None}
    arrays.update({k: np.asarray(v) for k, v in (extra_arrays or {}).items()})
    np.savez_compressed(os.path.join(out_dir, "results.npz"), **arrays)
    with open(os.path.join(out_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1, default=_json_default)


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def console_main() -> int:
    """The ``lmtcfe`` command: :func:`main` with the CPU exposed as one XLA device per core,
    which ``explain`` splits its batches across, unless ``XLA_FLAGS`` already sets the
    device count. XLA reads the flag when jax first starts a backend, which importing this
    module does not do."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()
    try:
        return main()
    except SystemExit as err:
        if isinstance(err.code, str):   # main's one-line errors; argparse's exit with 2 itself
            print(err.code, file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print("interrupted: the output folder is as it was", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(console_main())
