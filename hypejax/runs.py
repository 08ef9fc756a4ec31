"""A run directory: the decision log, progress lines and per-stage checkpoints.

    run_dir/metrics.jsonl      one JSON object per decision (``{"stage", "event", ...}``)
    run_dir/curves/NN_name.npz inner learning curves of stage NN (``"discovery/best_loss"``
                               per CMA-ES generation, ``"evaluation/mean_return"`` per PPO
                               update, ``"evaluation/best_fitness"`` [K, generations], ...)
    run_dir/stages/NN_name/    the state after stage NN (:func:`hypejax.checkpoint.save_tree`)
    run_dir/hierarchy/         the last state of a call (what :func:`hypejax.loop.load_hierarchy` reads)

Every stage folder is written atomically and carries its index, the config
hash, the env and the key in its (self-hashed) manifest; :meth:`RunDir.latest`
resumes from the last *complete* stage by that index, reports torn or edited
folders instead of failing on them, and refuses a checkpoint of another run.
Names read back from a checkpoint are confined to the run directory.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from hypejax import checkpoint

__all__ = ["RunDir", "LOG_NAME", "CONFIG_NAME", "to_json", "read_log", "write_tensorboard", "platform_info",
           "compilation_cache", "default_compilation_cache", "XLA_CACHE_ENV"]

LOG_NAME = "metrics.jsonl"
CONFIG_NAME = "config.txt"
RUN_KEYS = ("config_hash", "env", "key")


# The widest vector instruction set a CPU offers, by its /proc/cpuinfo flag.
_ISAS = (("AVX512", "avx512f"), ("AVX2", "avx2"), ("AVX", "avx"), ("SSE4_2", "sse4_2"))


def platform_info(cpuinfo: str | Path = "/proc/cpuinfo") -> dict:
    """What a run's floating-point results depend on besides its code, config
    and key: ``jax``/``jaxlib``/``numpy`` versions, the ``backend`` and its
    ``devices`` count, ``xla_flags`` (the ``XLA_FLAGS`` environment
    variable), the ``cpu`` model and ``cpu_isa``, its widest vector
    instruction set (``"AVX512"``, ``"AVX2"``, ...; None where ``cpuinfo``
    cannot be read, e.g. off Linux). XLA compiles for the CPU it runs on, so
    the same run can round differently, and so decide differently, on
    another CPU (RESULTS.md: ``--xla_cpu_max_isa`` changes a pusher run)."""
    import platform

    import jaxlib

    cpu, isa = platform.processor() or platform.machine(), None
    try:
        lines = Path(cpuinfo).read_text().splitlines()
    except OSError:
        lines = []
    field = {}
    for line in lines:
        name, _, value = line.partition(":")
        field.setdefault(name.strip(), value.strip())
    if field.get("model name"):
        cpu = field["model name"]
    if "flags" in field:
        flags = set(field["flags"].split())
        isa = next((n for n, f in _ISAS if f in flags), None)
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
            "backend": jax.default_backend(), "devices": jax.device_count(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "cpu": cpu, "cpu_isa": isa}


# Where the experiments keep compiled programs unless told otherwise: a
# directory, or "none" for no cache.
XLA_CACHE_ENV = "HYPEJAX_XLA_CACHE"


def default_compilation_cache() -> Path | None:
    """The directory :func:`compilation_cache` uses by default:
    ``$HYPEJAX_XLA_CACHE`` (``"none"``: no cache), else
    ``$XDG_CACHE_HOME/hypejax/xla`` (``~/.cache/hypejax/xla``)."""
    env = os.environ.get(XLA_CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "none") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hypejax" / "xla"


@contextlib.contextmanager
def compilation_cache(directory: str | Path | None) -> Iterator[Path | None]:
    """Inside the block, keep the XLA programs jax caches (those that take
    ``jax_persistent_cache_min_compile_time_secs``, 1 s by default, or more to
    compile) under ``directory``, and load them from there instead of
    compiling them again (jax's persistent compilation cache); afterwards the
    cache set before (if any) is back.

    A loop compiles the same programs again for every seed of a sweep (it
    frees them between seeds) and on a resume. The programs go into a
    subfolder per :func:`platform_info` (jax, jaxlib, backend, CPU model and
    widest vector ISA, ``XLA_FLAGS``), because XLA compiles for the CPU it
    runs on. A loaded program is the one XLA compiled, so results are the
    same with or without the cache. jax runs what it loads from there: give
    a directory no one else can write. ``None``: no cache. Yields the
    subfolder (None without a cache)."""
    from jax.experimental.compilation_cache import compilation_cache as cc

    if directory is None:
        yield None
        return
    info = platform_info()
    tag = {k: info[k] for k in ("jax", "jaxlib", "backend", "xla_flags", "cpu", "cpu_isa")}
    digest = hashlib.sha256(json.dumps(tag, sort_keys=True).encode()).hexdigest()[:12]
    path = Path(directory).expanduser() / f"{info['backend']}-{(info['cpu_isa'] or 'isa-unknown').lower()}-{digest}"
    path.mkdir(parents=True, exist_ok=True)
    before = jax.config.jax_compilation_cache_dir
    cc.set_cache_dir(str(path))
    cc.reset_cache()  # jax opens its cache once per process, on first use
    try:
        yield path
    finally:
        cc.set_cache_dir(before)
        cc.reset_cache()


def to_json(o: Any) -> Any:
    """``json.dumps`` default for numpy / JAX values (others as ``str``)."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, (np.ndarray, jax.Array)):
        return np.asarray(o).tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    return str(o)


class RunDir:
    """The log, progress and checkpoints of one run (``path`` None: in memory only).

    ``meta``: the run's identity (``config_hash``, ``env``, ``key``), written
    into every checkpoint and required of every checkpoint read back.
    ``progress_fn(stage, line, frames)`` receives every progress line with the
    frames spent so far; ``verbose`` also prints it as ``[hype NN] line``.
    """

    def __init__(self, path: str | Path | None, meta: dict, verbose: bool = True,
                 progress_fn: Callable[[int, str, int], None] | None = None):
        self.path = None if path is None else Path(path)
        self.meta, self.verbose, self.progress_fn = dict(meta), verbose, progress_fn
        self.log: list[dict] = []
        if self.path is not None:
            self.path.mkdir(parents=True, exist_ok=True)

    @property
    def stages(self) -> Path:
        return self.path / "stages"

    def emit(self, stage: int, events: list, frames: int = 0) -> None:
        """Log ``(event, fields)`` entries, show ``(None, text)`` ones
        (``frames``: spent so far, for progress)."""
        for event, fields in events:
            if event is None:
                if self.verbose:
                    print(f"[hype {stage:02d}] {fields}", flush=True)
                if self.progress_fn is not None:
                    self.progress_fn(stage, fields, int(frames))
                continue
            rec = json.loads(json.dumps({"stage": stage, "event": event, **fields}, default=to_json))
            self.log.append(rec)
            if self.path is not None:
                with open(self.path / LOG_NAME, "a") as f:
                    f.write(json.dumps(rec, sort_keys=True) + "\n")

    def say(self, stage: int, text: str, frames: int = 0) -> None:
        self.emit(stage, [(None, text)], frames)

    def clear(self) -> None:
        """Forget an earlier run in this directory (a fresh start)."""
        if self.path is not None:
            shutil.rmtree(self.stages, ignore_errors=True)
            shutil.rmtree(self.path / "curves", ignore_errors=True)
            (self.path / LOG_NAME).unlink(missing_ok=True)
        self.log = []

    def save_config(self, text: str) -> None:
        """``config.txt``: the configuration a fresh run starts with (atomic;
        nothing without a directory). A resume keeps it: its config hash
        equals the start's."""
        if self.path is None:
            return
        tmp = checkpoint.confine(self.path, f".{CONFIG_NAME}.tmp")
        tmp.write_text(text)
        os.replace(tmp, checkpoint.confine(self.path, CONFIG_NAME))

    def save_curves(self, name: str, curves: dict) -> None:
        """``curves/name.npz`` (atomic; nothing when ``curves`` is empty)."""
        if self.path is None or not curves:
            return
        d = self.path / "curves"
        d.mkdir(exist_ok=True)
        tmp = checkpoint.confine(d, f".{name}.tmp.npz")
        np.savez(tmp, **curves)
        os.replace(tmp, checkpoint.confine(d, f"{name}.npz"))

    def save(self, name: str, index: int, tree: Any) -> None:
        """The checkpoint of stage ``index`` as ``stages/name`` (atomic)."""
        if self.path is not None:
            meta = dict(self.meta, stage_index=int(index), stage_name=name, log_lines=len(self.log))
            checkpoint.save_tree(checkpoint.confine(self.stages, name), tree, meta)

    def save_final(self, index: int, tree: Any) -> None:
        if self.path is not None:
            meta = dict(self.meta, stage_index=int(index), stage_name="final", log_lines=len(self.log))
            checkpoint.save_tree(self.path / "hierarchy", tree, meta)

    def load(self, name: str) -> Any:
        """The tree of ``stages/name`` (a name read from a checkpoint: confined)."""
        tree, _ = checkpoint.load_tree(checkpoint.confine(self.stages, name),
                                       expect_metadata={k: self.meta[k] for k in RUN_KEYS})
        return tree

    def latest(self) -> tuple[Any, str, dict] | None:
        """``(tree, name, metadata)`` of the last complete stage (None: none).
        Torn or edited stage folders are reported and skipped; the log is cut
        back to where that stage left it."""
        complete, torn = checkpoint.scan(self.stages)
        for path, why in torn:
            self.say(0, f"ignoring the incomplete stage checkpoint {path.name}: {why}")
        if not complete:
            return None
        _, last = complete[-1]
        tree, meta = checkpoint.load_tree(last, expect_metadata={k: self.meta[k] for k in RUN_KEYS})
        n = meta.get("log_lines")
        if not (isinstance(n, int) and n >= 0):
            raise checkpoint.CheckpointError(f"checkpoint {last} records no log length; delete it to resume from "
                                             "the stage before, or start the run again")
        log = self.path / LOG_NAME
        lines = log.read_text().splitlines()[:n] if log.exists() else []
        if len(lines) < n:
            self.say(0, f"{log} holds {len(lines)} of the {n} decisions before stage {last.name}; "
                        "continuing with those")
        log.write_text("".join(line + "\n" for line in lines))
        self.log = [json.loads(line) for line in lines]
        return tree, last.name, meta


def read_log(run_dir: str | Path) -> list[dict]:
    """The decisions in ``run_dir/metrics.jsonl`` (lines that are not JSON
    objects, e.g. one torn by a kill, are skipped; no file: none)."""
    log = Path(run_dir) / LOG_NAME
    if not log.is_file():
        return []
    out = []
    for line in log.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def write_tensorboard(run_dir: str | Path, logdir: str | Path | None = None) -> Path:
    """TensorBoard event files of a run (needs the ``tensorboard`` extra,
    ``pip install hypejax[tensorboard]``): every inner curve of
    ``curves/NN_stage.npz`` as ``NN_stage/<name>/<metric>`` against its
    generation or update (a curve per option ``.../option<k>`` for
    ``[K, G]`` arrays), and every numeric field of the decision log as
    ``loop/<event>/<field>`` against the stage index. Returns ``logdir``
    (default ``run_dir/tensorboard``, replaced); view with
    ``tensorboard --logdir <it>``."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ImportError("write_tensorboard needs tensorboardX: pip install 'hypejax[tensorboard]'") from None
    run_dir = Path(run_dir)
    if not (run_dir / LOG_NAME).is_file():
        raise FileNotFoundError(f"{run_dir} holds no run ({LOG_NAME} is missing)")
    logdir = Path(logdir) if logdir is not None else run_dir / "tensorboard"
    shutil.rmtree(logdir, ignore_errors=True)
    w = SummaryWriter(str(logdir))
    try:
        for f in sorted((run_dir / "curves").glob("*.npz")):
            with np.load(f) as z:
                for key in z.files:
                    a = np.asarray(z[key], np.float64)
                    rows = [("", a)] if a.ndim == 1 else [(f"/option{k}", r) for k, r in enumerate(a.reshape(len(a), -1))]
                    for suffix, r in rows:
                        for step, v in enumerate(r):
                            if np.isfinite(v):
                                w.add_scalar(f"{f.stem}/{key}{suffix}", float(v), step)
        for rec in read_log(run_dir):
            for k, v in rec.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "stage" and np.isfinite(v):
                    w.add_scalar(f"loop/{rec.get('event')}/{k}", float(v), int(rec.get("stage", 0)))
    finally:
        w.close()
    return logdir
