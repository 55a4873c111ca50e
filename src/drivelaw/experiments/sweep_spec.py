"""W&B sweep specs (``sweeps/*.yaml``), read and expanded offline into the commands of their runs.

A spec is W&B's own sweep format, so ``wandb sweep SPEC`` + ``wandb agent`` run it unchanged::

    project: drivelaw                 # wandb sweep creates it where the runs' WandbLogger logs
    method: grid                      # grid | random (bayes needs W&B's server)
    metric: {name: test/l2_uniad_3s, goal: minimize}
    parameters:
      model.init_args.denoise_step: {values: [1, 5, 10]}
    command: [${env}, drivelaw, fit, --config, configs/stage3.yaml, --test_after_fit=true, ${args}]

A run is named by its index and the values of the parameters that vary (:func:`varying_parameters`).
:func:`expand` turns it into :class:`SweepRun` s the way a W&B agent would: ``grid`` is the
cartesian product of every parameter's values in spec order, ``random`` draws ``run_cap`` (or
``max_runs``) configurations from a seeded generator. The command macros are W&B's: ``${env}``,
``${interpreter}``, ``${program}``, ``${args}`` (``--name=value``), ``${args_no_hyphens}``
(``name=value``) and ``${args_json}``. The PyPI ``sweeps`` package does this too, but pins
numpy<2, so this is a small expander of drivelaw's own covering the distributions listed in
:data:`DISTRIBUTIONS`.
"""

from __future__ import annotations

import itertools
import json
import math
import random
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from drivelaw.errors import ConfigError

METHODS = ("grid", "random")
DISTRIBUTIONS = (
    "constant", "categorical", "int_uniform", "uniform", "q_uniform",
    "log_uniform_values", "q_log_uniform_values", "log_uniform", "normal",
)  # fmt: skip
MACROS = ("${env}", "${interpreter}", "${program}", "${args}", "${args_no_hyphens}", "${args_json}")
ARGS_MACROS = ("${args}", "${args_no_hyphens}", "${args_json}")


@dataclass(frozen=True)
class SweepRun:
    """One configuration of a sweep: its parameter values, the command that runs it, and the
    parameters that vary across the sweep (``None``: all of them), which alone name the run."""

    index: int
    params: dict[str, Any]
    command: list[str]
    varying: tuple[str, ...] | None = None

    @property
    def name(self) -> str:
        """A folder name: the run index and the values that vary across the sweep, e.g.
        ``001-denoise_step=5`` (the constant ``sampling_steps=10`` left out). The index makes it
        unique; characters other than letters, digits and ``_.=+-`` become ``_``."""
        shown = [key for key in self.params if self.varying is None or key in self.varying]
        values = "-".join(f"{key.rsplit('.', 1)[-1]}={short_value(self.params[key])}" for key in shown)
        return re.sub(r"[^A-Za-z0-9_.=+-]", "_", f"{self.index:03d}-{values}" if values else f"{self.index:03d}")[:120]


@dataclass
class SweepSpec:
    """A checked sweep spec: W&B's keys, with ``raw`` the whole YAML mapping."""

    path: Path
    method: str
    metric: dict[str, str]
    parameters: dict[str, dict[str, Any]]
    command: list[str]
    program: str | None = None
    run_cap: int | None = None
    raw: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.raw.get("name") or self.path.stem


def short_value(value: Any) -> str:
    """A value as a run's name and the report's labels show it: 3 significant digits for floats,
    the file stem for an overlay path (``configs/ablations/representation_bev.yaml`` -> ``representation_bev``)."""
    if isinstance(value, float):
        return f"{value:.3g}"
    text = str(value)
    return Path(text).stem if "/" in text and text.endswith((".yaml", ".yml")) else text


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a W&B sweep spec; a :class:`ConfigError` names the key and the fix."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep spec {path} does not exist; give a file such as sweeps/denoise_step.yaml")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"sweep spec {path} is not valid YAML: {error}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"sweep spec {path} must be a mapping with method, metric, parameters and command")
    where = f"sweep spec {path}"
    method = raw.get("method")
    if method == "bayes":
        raise ConfigError(f"{where}: method bayes needs W&B's sweep server (wandb sweep + wandb agent); offline, use grid or random")
    if method not in METHODS:
        raise ConfigError(f"{where}: method {method!r} is not one of {', '.join(METHODS)}")
    metric = raw.get("metric")
    if not isinstance(metric, dict) or not isinstance(metric.get("name"), str):
        raise ConfigError(f"{where}: metric must be a mapping with a name (e.g. {{name: test/l2_uniad_3s, goal: minimize}})")
    if metric.get("goal", "minimize") not in ("minimize", "maximize"):
        raise ConfigError(f"{where}: metric.goal {metric.get('goal')!r} must be minimize or maximize")
    parameters = raw.get("parameters")
    if not isinstance(parameters, dict) or not parameters:
        raise ConfigError(f"{where}: parameters must map at least one name to its values")
    for name, definition in parameters.items():
        _check_parameter(where, name, definition, method)
    command = raw.get("command")
    if command is None:
        command = ["${env}", "${interpreter}", "${program}", "${args}"]
    if not isinstance(command, list) or not all(isinstance(part, str) for part in command):
        raise ConfigError(f"{where}: command must be a list of strings, e.g. [${{env}}, drivelaw, fit, ..., ${{args}}]")
    for part in command:
        for macro in re.findall(r"\$\{[^}]*\}", part):
            if macro not in MACROS:
                raise ConfigError(f"{where}: command macro {macro} is not one of {', '.join(MACROS)}")
    if not any(part in ARGS_MACROS for part in command):
        raise ConfigError(f"{where}: command has no ${{args}}, so the parameters would never reach the run")
    if "${program}" in command and not raw.get("program"):
        raise ConfigError(f"{where}: command uses ${{program}} but the spec names no program")
    run_cap = raw.get("run_cap")
    if run_cap is not None and (not isinstance(run_cap, int) or run_cap < 1):
        raise ConfigError(f"{where}: run_cap {run_cap!r} must be a positive integer")
    return SweepSpec(path, method, metric, parameters, command, raw.get("program"), run_cap, raw)


def _check_parameter(where: str, name: str, definition: Any, method: str) -> None:
    if not isinstance(definition, dict):
        raise ConfigError(f"{where}: parameter {name} must be a mapping such as {{values: [1, 5, 10]}}")
    if "parameters" in definition:
        raise ConfigError(f"{where}: parameter {name} nests parameters; name it with dots instead (model.init_args.x)")
    distribution = _distribution(definition)
    if distribution not in DISTRIBUTIONS:
        raise ConfigError(f"{where}: parameter {name}: distribution {distribution!r} is not one of {', '.join(DISTRIBUTIONS)}")
    if distribution == "categorical" and (not isinstance(definition.get("values"), list) or not definition["values"]):
        raise ConfigError(f"{where}: parameter {name}: values must be a non-empty list")
    if "probabilities" in definition:
        probabilities = definition["probabilities"]
        if len(probabilities) != len(definition.get("values", [])) or not math.isclose(sum(probabilities), 1.0):
            raise ConfigError(f"{where}: parameter {name}: probabilities must match values one to one and sum to 1")
    if distribution in ("int_uniform", "uniform", "q_uniform", "log_uniform_values", "q_log_uniform_values", "log_uniform"):
        if "min" not in definition or "max" not in definition or not definition["min"] < definition["max"]:
            raise ConfigError(f"{where}: parameter {name}: {distribution} needs min < max")
        if distribution in ("log_uniform_values", "q_log_uniform_values") and definition["min"] <= 0:
            raise ConfigError(f"{where}: parameter {name}: {distribution} needs min > 0 (they are the values themselves)")
    if distribution == "normal" and "sigma" not in definition:
        raise ConfigError(f"{where}: parameter {name}: normal needs mu and sigma")
    if method == "grid" and distribution not in ("constant", "categorical", "int_uniform"):
        raise ConfigError(f"{where}: parameter {name}: grid needs discrete values, not a {distribution} distribution; "
                          "list them under values, or use method: random")  # fmt: skip


def _distribution(definition: dict) -> str:
    if "distribution" in definition:
        return definition["distribution"]
    if "value" in definition:
        return "constant"
    if "values" in definition:
        return "categorical"
    if isinstance(definition.get("min"), int) and isinstance(definition.get("max"), int):
        return "int_uniform"
    return "uniform"


def varying_parameters(spec: SweepSpec) -> tuple[str, ...]:
    """The parameters whose value can differ between runs: not ``value:`` constants nor one-value
    lists. Read from the spec, not from the runs drawn, so that ``--max-runs 1`` names its run as
    the full sweep does."""
    def varies(definition: dict) -> bool:
        distribution = _distribution(definition)
        return distribution != "constant" and not (distribution == "categorical" and len(definition["values"]) == 1)

    return tuple(name for name, definition in spec.parameters.items() if varies(definition))


def grid_values(definition: dict) -> list[Any]:
    distribution = _distribution(definition)
    if distribution == "constant":
        return [definition["value"]]
    if distribution == "int_uniform":
        return list(range(definition["min"], definition["max"] + 1))
    return list(definition["values"])


def draw_value(definition: dict, rng: random.Random) -> Any:
    """One value of a parameter, drawn as W&B's random search draws it."""
    distribution = _distribution(definition)
    low, high = definition.get("min"), definition.get("max")
    if distribution == "constant":
        return definition["value"]
    if distribution == "categorical":
        return rng.choices(definition["values"], weights=definition.get("probabilities"))[0]
    if distribution == "int_uniform":
        return rng.randint(low, high)
    if distribution == "uniform":
        return rng.uniform(low, high)
    if distribution == "q_uniform":
        q = definition.get("q", 1.0)
        return round(rng.uniform(low, high) / q) * q
    if distribution == "log_uniform_values":
        return math.exp(rng.uniform(math.log(low), math.log(high)))
    if distribution == "q_log_uniform_values":
        q = definition.get("q", 1.0)
        return round(math.exp(rng.uniform(math.log(low), math.log(high))) / q) * q
    if distribution == "log_uniform":  # W&B: min and max are natural logs of the bounds
        return math.exp(rng.uniform(low, high))
    return rng.gauss(definition.get("mu", 0.0), definition["sigma"])


def configurations(spec: SweepSpec, max_runs: int | None = None, seed: int = 0) -> list[dict[str, Any]]:
    """The parameter values of every run, in the order the runs go."""
    names = list(spec.parameters)
    if spec.method == "grid":
        grid = [dict(zip(names, values)) for values in itertools.product(*(grid_values(spec.parameters[n]) for n in names))]
        caps = [cap for cap in (max_runs, spec.run_cap) if cap is not None]
        return grid[: min(caps)] if caps else grid
    count = max_runs or spec.run_cap
    if not count:
        raise ConfigError(f"sweep spec {spec.path}: a random sweep runs until stopped; set run_cap in the spec or pass --max-runs N")
    rng = random.Random(seed)
    return [{name: draw_value(spec.parameters[name], rng) for name in names} for _ in range(count)]


def format_value(value: Any) -> str:
    """A parameter value as W&B writes it on a command line (``True`` for booleans, repr-exact floats)."""
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


def render_command(
    spec: SweepSpec, params: dict[str, Any], extra_configs: list[str] = (), extra_args: list[str] = (), interpreter: str = "python"
) -> list[str]:
    """``spec.command`` with its macros filled in for ``params``. ``extra_configs`` (as ``--config
    FILE``) and then ``extra_args`` go in just before the parameters, so the spec's configs come
    first and the sweep's values still win (``--extra-config configs/tiny.yaml`` runs any sweep on CPU).
    The values must come last: a row's overlay may replace the model's class (the baselines), which
    keeps only the options that class has, and ``-- --model.init_args.video_checkpoint=...`` after it
    would be refused. So an overlay never sets what the user is meant to give after ``--`` (the
    weights folders of the representation rows are left unset there, not set to null)."""
    args = [f"--{name}={format_value(value)}" for name, value in params.items()]
    command: list[str] = []
    for part in spec.command:
        if part in ARGS_MACROS:
            for extra in extra_configs:
                command += ["--config", str(extra)]
            command += list(extra_args)
            if part == "${args}":
                command += args
            elif part == "${args_no_hyphens}":
                command += [arg[2:] for arg in args]
            else:
                command.append(json.dumps(params))
        else:
            command.append(part.replace("${env}", "/usr/bin/env").replace("${interpreter}", interpreter)
                           .replace("${program}", spec.program or ""))  # fmt: skip
    return command


def expand(
    spec: SweepSpec, max_runs: int | None = None, extra_configs: list[str] = (), extra_args: list[str] = (), seed: int = 0
) -> list[SweepRun]:
    """Every run of ``spec`` as W&B's agent would start it, offline."""
    varying = varying_parameters(spec)
    return [
        SweepRun(index, params, render_command(spec, params, extra_configs, extra_args), varying)
        for index, params in enumerate(configurations(spec, max_runs, seed))
    ]
