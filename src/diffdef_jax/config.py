"""gin composition for experiments: files, command-line bindings, resolved text and stable hashes.

An experiment is composed, in this order (later bindings override earlier ones):

1. ``configs/base.gin``;
2. the ``include`` statements of ``experiments/NAME.gin`` (the task file
   ``configs/tasks/T.gin`` and the model file ``configs/models/M.gin``);
3. the scale preset ``configs/presets/PRESET.gin`` (``tiny``, ``cpu``, ``paper``);
4. the remaining bindings of ``experiments/NAME.gin`` (e.g. the number of demos);
5. command-line bindings (``--gin_binding "a.b = 1"``, repeatable; one argument may hold several
   bindings separated by ``;`` or newlines, which is how the Makefile's ``GIN=`` arrives).

``compose`` returns a :class:`ResolvedConfig` with the resolved gin text (``gin.config_str()``)
and its SHA-256; ``config_subset`` renders the resolved values (bindings over the code's
defaults, macros expanded) of the configurables of chosen modules as canonical text, which the
pipeline hashes into per-stage cache keys.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util  # noqa: F401  (gin's include path needs importlib.util loaded)
import inspect
import os
import re
import tokenize
from collections.abc import Iterable, Sequence
from pathlib import Path

import gin

#: Repository root (this file lives in src/diffdef_jax/); override with DIFFDEF_ROOT.
REPO_ROOT = Path(os.environ.get("DIFFDEF_ROOT", Path(__file__).resolve().parents[2]))
CONFIG_DIR = REPO_ROOT / "configs"
EXPERIMENTS_DIR = REPO_ROOT / "experiments"
PRESETS_DIR = CONFIG_DIR / "presets"
DEFAULT_PRESET = "cpu"

#: Modules whose gin configurables experiments may bind. Each is imported (if it exists yet)
#: before parsing, so that gin knows their configurables.
CONFIGURABLE_MODULES: tuple[str, ...] = (
    "diffdef_jax.pipeline",
    "diffdef_jax.eval.report",
    "diffdef_jax.sim.scene",
    "diffdef_jax.sim.env",
    "diffdef_jax.sim.backends",
    "diffdef_jax.sim.camera",
    "diffdef_jax.sim.tasks.retraction",
    "diffdef_jax.sim.tasks.packaging",
    "diffdef_jax.sim.experts",
    "diffdef_jax.data.store",
    "diffdef_jax.data.splits",
    "diffdef_jax.data.demos",
    "diffdef_jax.data.controller",
    "diffdef_jax.models.pointnet",
    "diffdef_jax.models.diffdef",
    "diffdef_jax.models.pointconv",
    "diffdef_jax.models.defgoalnet",
    "diffdef_jax.models.deformernet",
    "diffdef_jax.diffusion.schedule",
    "diffdef_jax.diffusion.samplers",
    "diffdef_jax.train",
    "diffdef_jax.train.loop",
    "diffdef_jax.train.state",
    "diffdef_jax.train.checkpoint",
    "diffdef_jax.sampling",
    "diffdef_jax.normalize",
    "diffdef_jax.eval.metrics",
    "diffdef_jax.eval.servo",
)


def import_configurables(modules: Iterable[str] = CONFIGURABLE_MODULES) -> list[str]:
    """Import each module that exists (registering its gin configurables); return those imported.

    A module that is not written yet is skipped; an error raised *inside* an existing module
    propagates (it is a bug, not a missing piece).
    """
    done = []
    for name in modules:
        try:
            if importlib.util.find_spec(name) is None:
                continue
        except ModuleNotFoundError:  # a parent package is missing
            continue
        importlib.import_module(name)
        done.append(name)
    return done


def _names(directory: Path) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.gin")) if directory.is_dir() else []


def available_experiments() -> list[str]:
    """Names NAME of the files experiments/NAME.gin."""
    return _names(EXPERIMENTS_DIR)


def available_presets() -> list[str]:
    """Names NAME of the files configs/presets/NAME.gin."""
    return _names(PRESETS_DIR)


def experiment_path(name: str) -> Path:
    """``experiments/NAME.gin`` (or ``name`` itself if it is a path to a .gin file)."""
    if not name:
        raise ValueError("experiment name is empty")
    p = Path(name)
    if p.suffix == ".gin" and p.is_file():
        return p.resolve()
    path = EXPERIMENTS_DIR / f"{name}.gin"
    if not path.is_file():
        raise ValueError(
            f"unknown experiment {name!r}: no {path}. Available: "
            + (", ".join(available_experiments()) or "(none)")
        )
    return path


def preset_path(name: str) -> Path:
    """``configs/presets/NAME.gin``; ValueError listing the presets when missing."""
    path = PRESETS_DIR / f"{name}.gin"
    if not name or not path.is_file():
        raise ValueError(
            f"unknown preset {name!r}: no {path}. Available: "
            + (", ".join(available_presets()) or "(none)")
        )
    return path


def split_bindings(bindings: Iterable[str] | str | None) -> list[str]:
    """Split binding arguments into single gin statements (on newlines and top-level ``;``)."""
    if bindings is None:
        return []
    if isinstance(bindings, str):
        bindings = [bindings]
    out: list[str] = []
    for arg in bindings:
        if not isinstance(arg, str):
            raise ValueError(f"gin binding must be a string, got {type(arg).__name__}")
        cur, quote, depth = [], None, 0
        for ch in arg:
            if quote:
                quote = None if ch == quote else quote
            elif ch in "'\"":
                quote = ch
            elif ch in "([{":
                depth += 1
            elif ch in ")]}":
                depth -= 1
            elif ch in ";\n" and depth <= 0:
                out.append("".join(cur))
                cur = []
                continue
            cur.append(ch)
        out.append("".join(cur))
    return [b.strip() for b in out if b.strip()]


_INCLUDE_RE = re.compile(r"""^\s*include\s+(['"])(.+?)\1\s*(#.*)?$""")


def _split_includes(text: str) -> tuple[list[str], str]:
    """(included file names, the text with the include lines blanked out)."""
    includes, rest = [], []
    for line in text.splitlines():
        m = _INCLUDE_RE.match(line)
        if m:
            includes.append(m.group(2))
            rest.append("")  # keep line numbers for gin's error messages
        else:
            rest.append(line)
    return includes, "\n".join(rest) + "\n"


def _find_config_file(name: str) -> Path:
    p = Path(name)
    if p.is_absolute():
        if p.is_file():
            return p
    else:
        for base in (CONFIG_DIR, REPO_ROOT, EXPERIMENTS_DIR):
            if (base / p).is_file():
                return base / p
    raise ValueError(f"gin include {name!r} not found (searched {CONFIG_DIR}, {REPO_ROOT})")


def _gin_errors(what: str):
    class _Ctx:
        def __enter__(self):
            return self

        def __exit__(self, typ, exc, tb):
            if exc is None or isinstance(exc, ValueError):
                return False
            if isinstance(exc, (SyntaxError, TypeError, OSError, AttributeError,
                                tokenize.TokenError)):  # TokenError: e.g. 'x = (' unclosed
                raise ValueError(f"{what}: {type(exc).__name__}: {exc}") from None
            return False

    return _Ctx()


@dataclasses.dataclass(frozen=True)
class ResolvedConfig:
    """The outcome of :func:`compose`: what was parsed, the resolved text and its hash."""

    experiment: str | None
    preset: str | None
    files: tuple[str, ...]
    bindings: tuple[str, ...]
    text: str
    hash: str

    def header(self) -> str:
        """A comment block naming the sources; prefixed to saved config files."""
        lines = [f"# experiment: {self.experiment}", f"# preset: {self.preset}"]
        lines += [f"# file: {f}" for f in self.files]
        lines += [f"# binding: {b}" for b in self.bindings]
        lines.append(f"# config hash: {self.hash}")
        return "\n".join(lines) + "\n"


def _register_search_paths() -> None:
    for p in (str(CONFIG_DIR), str(REPO_ROOT)):
        if p not in gin.config._LOCATION_PREFIXES:
            gin.add_config_file_search_path(p)


def compose(
    experiment: str | None = None,
    preset: str | None = DEFAULT_PRESET,
    bindings: Iterable[str] | str | None = (),
    *,
    base: bool = True,
    files: Sequence[str | os.PathLike] = (),
) -> ResolvedConfig:
    """Clear gin and parse base + experiment includes + preset + experiment + bindings.

    ``files`` are extra gin files parsed after the experiment and before ``bindings``.
    Raises ValueError for an unknown experiment/preset, a missing include, a gin syntax error
    or a binding of an unknown configurable/parameter.
    """
    import_configurables()
    _register_search_paths()
    gin.clear_config()
    parsed: list[str] = []
    binding_list = split_bindings(bindings)

    def parse_file(path: Path):
        with _gin_errors(f"in {path}"):
            gin.parse_config_file(str(path))
        parsed.append(str(path))

    if base:
        parse_file(CONFIG_DIR / "base.gin")
    exp_rest = None
    if experiment is not None:
        exp_file = experiment_path(experiment)
        includes, exp_rest = _split_includes(exp_file.read_text())
        for inc in includes:
            parse_file(_find_config_file(inc))
    if preset is not None:
        parse_file(preset_path(preset))
    if exp_rest is not None:
        with _gin_errors(f"in {exp_file}"):
            gin.parse_config(exp_rest)
        parsed.append(str(exp_file))
    for f in files:
        parse_file(Path(f))
    for b in binding_list:
        with _gin_errors(f"in --gin_binding {b!r}"):
            gin.parse_config(b)
    text = gin.config_str()
    name = None if experiment is None else Path(experiment).stem
    return ResolvedConfig(
        experiment=name,
        preset=preset,
        files=tuple(parsed),
        bindings=tuple(binding_list),
        text=text,
        hash=stable_hash(text),
    )


def stable_hash(text: str, n: int = 12) -> str:
    """First ``n`` hex digits of the SHA-256 of ``text`` with whitespace-only lines dropped."""
    canon = "\n".join(line.rstrip() for line in text.splitlines() if line.strip())
    return hashlib.sha256(canon.encode("utf-8")).hexdigest()[:n]


# ------------------------------------------------------------------ resolved subsets

def _resolve(value, depth: int = 0):
    """Expand gin macro references (``%X``) to their bound values; others to '@selector'."""
    if depth > 20:
        raise ValueError("gin macro references nest too deep (a cycle?)")
    if isinstance(value, gin.config.ConfigurableReference):
        *scopes, selector = value.scoped_selector.split("/")
        if selector in ("gin.macro", "macro") and scopes:
            key = ("/".join(scopes), value.configurable.selector)
            if key in gin.config._CONFIG and "value" in gin.config._CONFIG[key]:
                return _resolve(gin.config._CONFIG[key]["value"], depth + 1)
        return f"@{value.scoped_selector}{'()' if value.evaluate else ''}"
    if isinstance(value, (list, tuple)):
        return type(value)(_resolve(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return {k: _resolve(v, depth + 1) for k, v in value.items()}
    return value


_PLAIN = (int, float, str, bool, type(None))


def _plain(value) -> bool:
    if isinstance(value, _PLAIN):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def _defaults(configurable) -> dict:
    fn = configurable.wrapped
    try:
        target = fn.__init__ if inspect.isclass(fn) else fn
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return {}
    out = {}
    for name, p in sig.parameters.items():
        if p.default is inspect.Parameter.empty or name == "self":
            continue
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        if (configurable.denylist and name in configurable.denylist) or (
            configurable.allowlist and name not in configurable.allowlist
        ):
            continue  # gin can never bind it: not configuration
        out[name] = p.default if _plain(p.default) else f"<{type(p.default).__name__}>"
    return out


def _matches(cfg, prefixes: Sequence[str]) -> bool:
    """Whether the configurable's gin selector or its Python ``module.qualname`` has a prefix
    (at a dot boundary) in ``prefixes``."""
    fn = cfg.wrapped
    names = [cfg.selector]
    if getattr(fn, "__module__", None):
        names.append(f"{fn.__module__}.{getattr(fn, '__qualname__', cfg.name)}")
    return any(n == p or n.startswith(p + ".") for n in names for p in prefixes)


def config_subset(module_prefixes: Sequence[str]) -> str:
    """Canonical text of the resolved parameters of configurables in ``module_prefixes``.

    A configurable belongs to a prefix when its gin selector or its Python ``module.qualname``
    starts with it (so ``diffdef_jax.models.deformernet`` selects ``DeformerNet`` even when it is
    registered under the module name ``diffdef_jax.models``).

    One line ``[scope/]module.name.param = repr(value)`` per parameter, sorted: gin bindings
    (macros expanded) over the code's default values (non-literal defaults appear as their type
    name). Call after :func:`compose`. Changing any binding or default of those configurables
    changes the text, and so the hash of a stage that depends on them.
    """
    rows: dict[str, str] = {}
    for _, cfg in list(gin.config._REGISTRY.items()):
        if not _matches(cfg, module_prefixes):
            continue
        for param, val in _defaults(cfg).items():
            rows[f"{cfg.selector}.{param}"] = repr(val)
    for (scope, selector), params in gin.config._CONFIG.items():
        try:
            cfg = gin.config._REGISTRY[selector]
        except KeyError:
            continue
        if not _matches(cfg, module_prefixes):
            continue
        prefix = f"{scope}/" if scope else ""
        for param, val in params.items():
            rows[f"{prefix}{cfg.selector}.{param}"] = repr(_resolve(val))
    return "".join(f"{k} = {rows[k]}\n" for k in sorted(rows))
