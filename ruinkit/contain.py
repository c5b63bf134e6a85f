"""Open untrusted scenes in a child process first, with time and memory limits.

OpenUSD's parsers recurse on nesting: a crafted ``.usda`` with 50,000 nested dictionaries or
100,000 nested prims overflows the C stack and kills the process with SIGSEGV (OpenUSD issue
#4215), and some files grow without bound while they parse. A pipeline tool opens scenes from
others, so the CLI (``apply``, ``inspect``, ``validate``) first opens and traverses the scene
in a fresh interpreter under ``RLIMIT_AS`` and a wall-clock timeout; only a scene that child
survived is opened in the ruinkit process. Whatever goes wrong in the child becomes one
:class:`~ruinkit.errors.RuinkitError` line. The child also measures the prim tree, so scenes
beyond the documented limits (docs/limits.md) are refused before any work.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from ruinkit.errors import RuinkitError

#: Deepest prim nesting accepted (path elements below the pseudo-root).
MAX_PRIM_DEPTH = 256
#: Seconds the child may spend opening the scene (env RUINKIT_OPEN_TIMEOUT overrides).
OPEN_TIMEOUT_S = 300.0
#: Address space of the child in MiB (env RUINKIT_OPEN_MEMORY_MB overrides).
OPEN_MEMORY_MB = 8192


@dataclass(frozen=True)
class Probe:
    prims: int
    meshes: int
    depth: int
    findings: list | None = None  # validation findings (dicts), when asked for


def _limit(name: str, default: float) -> float:
    value = os.environ.get(name)
    if not value:
        return default
    try:
        number = float(value)
    except ValueError:
        raise RuinkitError(f"{name}={value!r} is not a number") from None
    if not number > 0:
        raise RuinkitError(f"{name} must be positive, not {value!r}")
    return number


def probe(path: str | Path, *, validate: bool = False, timeout: float | None = None,
          memory_mb: float | None = None) -> Probe:
    """Open ``path`` (composed: sublayers, references, payloads) in a child process.

    Returns what the child measured; raises RuinkitError naming the problem when the child
    crashed, ran out of time or memory, or found the scene unreadable or beyond the limits.
    """
    path = Path(path)
    timeout = timeout or _limit("RUINKIT_OPEN_TIMEOUT", OPEN_TIMEOUT_S)
    memory_mb = memory_mb or _limit("RUINKIT_OPEN_MEMORY_MB", OPEN_MEMORY_MB)
    cmd = [sys.executable, "-m", "ruinkit.contain", str(path.resolve()), str(int(memory_mb)),
           "1" if validate else "0"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise RuinkitError(f"opening {path} took more than {timeout:g} s; it is too large or malformed "
                           "(raise RUINKIT_OPEN_TIMEOUT if it is a real scene)") from None
    answer = None
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            try:
                answer = json.loads(line)
            except ValueError:
                pass
            break
    if proc.returncode < 0 or answer is None:
        sig = -proc.returncode
        try:
            what = signal.Signals(sig).name if proc.returncode < 0 else f"exit code {proc.returncode}"
        except ValueError:
            what = f"signal {sig}"
        if proc.returncode < 0 and sig in (signal.SIGSEGV, signal.SIGBUS):
            raise RuinkitError(f"USD's parser crashed on {path} ({what}): the file is malformed or nested "
                               "too deeply (OpenUSD issue #4215); fix or re-export it")
        if proc.returncode < 0 and sig in (signal.SIGKILL, signal.SIGABRT):
            raise RuinkitError(f"opening {path} was killed ({what}), probably for lack of memory "
                               f"(limit {memory_mb:g} MiB, RUINKIT_OPEN_MEMORY_MB); the file is malformed or too large")
        raise RuinkitError(f"USD could not open {path} ({what}); the file is malformed")
    if answer.get("error"):
        raise RuinkitError(answer["error"])
    result = Probe(answer["prims"], answer["meshes"], answer["depth"], answer.get("findings"))
    if result.depth > MAX_PRIM_DEPTH:
        raise RuinkitError(f"{path} nests prims {result.depth} levels deep; ruinkit takes at most "
                           f"{MAX_PRIM_DEPTH} (see docs/limits.md): flatten the hierarchy")
    return result


def _child(path: str, memory_mb: int, validate: bool) -> dict:
    import resource

    limit = int(memory_mb) * 1024 * 1024
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    try:
        import ruinkit  # noqa: F401  (schema registered before the first stage)
        from pxr import Tf, Usd

        from ruinkit.pipeline import tf_message

        try:
            stage = Usd.Stage.Open(path)
        except Tf.ErrorException as exc:
            return {"error": f"{path} is not a readable USD file ({tf_message(exc)})"}
        if stage is None:
            return {"error": f"{path} is not a readable USD file"}
        prims = meshes = depth = 0
        try:
            for prim in stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)):
                prims += 1
                depth = max(depth, prim.GetPath().pathElementCount)
                if prim.GetTypeName() == "Mesh":  # read what every processor reads
                    meshes += 1
                    for name in ("points", "faceVertexCounts", "faceVertexIndices"):
                        attr = prim.GetAttribute(name)
                        if attr:
                            attr.Get()
        except Tf.ErrorException as exc:
            return {"error": f"{path}: USD cannot read it ({tf_message(exc)}); the file is malformed"}
        answer = {"prims": prims, "meshes": meshes, "depth": depth}
        if validate and depth <= MAX_PRIM_DEPTH:
            from dataclasses import asdict

            from ruinkit.validation import validate_stage

            answer["findings"] = [asdict(f) for f in validate_stage(stage)]
        return answer
    except MemoryError:
        return {"error": f"opening {path} needs more than {memory_mb} MiB of memory "
                         "(RUINKIT_OPEN_MEMORY_MB); the file is malformed or too large"}
    except RecursionError:
        return {"error": f"{path} is nested too deeply to read; flatten or re-export it"}


if __name__ == "__main__":
    sys.setrecursionlimit(10_000)
    out = _child(sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1")
    sys.stdout.write("\n" + json.dumps(out) + "\n")
    sys.stdout.flush()
    os._exit(0)  # skip USD's teardown of a huge stage
