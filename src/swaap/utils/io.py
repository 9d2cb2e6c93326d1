"""Atomic artifact writes, file hashes and run metadata."""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import torch


def _atomic_write(path: str | os.PathLike, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temporary file in the same folder, then rename over ``path``."""
    return _atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write_text(text: str, path: str | os.PathLike) -> Path:
    return _atomic_write(path, lambda f: f.write(text.encode()))


def atomic_write_json(obj: Any, path: str | os.PathLike) -> Path:
    return atomic_write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n", path)


def atomic_copy(src: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Copy file ``src`` to ``path`` through a temporary file in ``path``'s folder."""
    import shutil

    def write(f) -> None:
        with open(src, "rb") as g:
            shutil.copyfileobj(g, f)

    return _atomic_write(path, write)


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class UnsafeNameError(ValueError):
    """A user-given name that would not stay one file inside its folder."""


def safe_name(name: str, what: str = "name") -> str:
    """``name`` if it can be used as one file name inside an output folder, else an
    :class:`UnsafeNameError` naming ``what`` (e.g. ``"--name"``): no path separators, no '..',
    no leading '.', no control characters, at most 128 characters."""
    if not isinstance(name, str) or not name.strip():
        raise UnsafeNameError(f"{what} must be a non-empty name, got {name!r}")
    seps = {"/", "\\", os.sep, *([os.altsep] if os.altsep else [])}
    problem = None
    if any(s in name for s in seps):
        problem = "contains a path separator"
    elif ".." in name:
        problem = "contains '..'"
    elif name.startswith("."):
        problem = "starts with '.'"
    elif any(ord(c) < 32 or ord(c) == 127 for c in name):
        problem = "contains a control character"
    elif len(name) > 128:
        problem = "is longer than 128 characters"
    if problem:
        raise UnsafeNameError(
            f"{what} {name!r} {problem}: it names files inside the output folder, so it must be "
            "a plain file name (letters, digits, '-', '_', '.'; no '/', no '..', not starting "
            "with '.')"
        )
    return name


class NotWritableError(OSError):
    """An output location that cannot be written (checked before the work that fills it)."""


def check_writable(path: str | os.PathLike, what: str, directory: bool = False) -> Path:
    """Make sure the output ``path`` (a file, or with ``directory`` a folder) can be written
    before any long work: create the folder it goes in (with its parents) and a temporary file
    there, then remove both again (only what this check created), so a later failure leaves no
    trace. Raises :class:`NotWritableError` naming ``what`` and the path."""
    path = Path(path)
    folder = path if directory else path.parent
    if not directory and path.is_dir():
        raise NotWritableError(f"{what} {path} is a folder; expected the path of a file")
    if directory and path.exists() and not path.is_dir():
        raise NotWritableError(f"{what} {path} is a file; expected a folder")
    created = []  # the folders this check makes, innermost first
    p = folder
    while not p.exists() and p != p.parent:
        created.append(p)
        p = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".swaap-write-test.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        why = e.strerror or str(e)
        if isinstance(e, FileExistsError | NotADirectoryError):
            why = f"{p} is a file, not a folder"
        elif e.filename and str(e.filename) != str(folder):
            why += f" ({e.filename})"
        raise NotWritableError(
            f"{what} {path} cannot be written: {why}; choose another location or fix its "
            "permissions (checked before any work, so nothing was lost)"
        ) from e
    finally:
        for d in created:
            with contextlib.suppress(OSError):
                d.rmdir()
    return path


def git_revision(cwd: str | os.PathLike | None = None) -> str:
    """The current git commit (with '-dirty' when the tree has changes), or 'unknown'."""
    cwd = cwd or Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


#: CPU features that decide which float kernels (and so which last bits) torch and MuJoCo use
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl",
             "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile")  # fmt: skip


def cpu_info() -> dict[str, Any]:
    """The CPU model and the ISA flags that matter for float results (Linux /proc/cpuinfo; other
    systems give platform's processor string and no flags)."""
    import platform

    model, flags, fields = platform.processor() or platform.machine(), set(), {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():  # the first processor's block is enough
                    break
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    model = fields.get("model name", model)
    flags = set(fields.get("flags", fields.get("Features", "")).split())
    # a VM's model name can be generic ("Intel Xeon Processor"): family/model/stepping tell apart
    ident = [fields.get(k) for k in ("vendor_id", "cpu family", "model", "stepping")]
    return {
        "cpu_model": model,
        "cpu_id": " ".join(x for x in ident if x) or None,
        "cpu_flags": [f for f in ISA_FLAGS if f in flags],
        "cpu_count": os.cpu_count(),
    }


def runtime_fingerprint(runtime: dict[str, Any]) -> tuple:
    """What two runs must share for their float results (MPC returns included) to be equal
    bitwise: CPU model and ISA flags, threads, device, torch / MuJoCo / dm_control releases and
    the planner's compile and fused-kernel flags. Older records without a CPU model never match."""
    keys = ("cpu_model", "cpu_id", "cpu_flags", "threads", "device", "gpu", "torch", "mujoco",
            "dm_control", "compiled_planner", "fused_kernels")  # fmt: skip
    if not runtime.get("cpu_model"):
        return ("unknown", id(runtime))
    # records from before the fused kernels existed ran without them
    defaults = {"fused_kernels": False}
    return tuple(json.dumps(runtime.get(k, defaults.get(k)), sort_keys=True) for k in keys)


def native_bf16(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """(whether ``device`` computes bf16 natively, why not). CUDA devices of compute capability
    8.0 or higher do, and so do CPUs with AVX512-BF16 or AMX-BF16 (oneDNN then runs bf16 GEMMs
    at about twice the fp32 rate). Other CPUs emulate bf16, which is slower than fp32."""
    device = torch.device(device)
    if device.type == "cuda":
        major, _ = torch.cuda.get_device_capability(device)
        return major >= 8, f"CUDA capability {major}.x has no native bf16"
    if device.type != "cpu":
        return False, f"no bf16 path for {device.type}"
    from swaap.utils.io import cpu_info

    cpu = cpu_info()
    if {"avx512_bf16", "amx_bf16"} & set(cpu["cpu_flags"]):
        return True, ""
    return False, f"this CPU ({cpu['cpu_model']}) has neither AVX512-BF16 nor AMX-BF16"


def runtime_info(device: str | torch.device = "cpu") -> dict[str, Any]:
    """What the numbers of a stage depend on besides its config: float results (and everything
    an MPC rollout does with them) differ bitwise between torch thread counts and devices, and
    episode returns move with the MuJoCo release (its physics changes between versions)."""
    from swaap.worldmodels.registry import acceleration

    fast = acceleration()
    return {
        "torch": torch.__version__,
        "mujoco": _version("mujoco"),
        "dm_control": _version("dm-control"),
        "threads": torch.get_num_threads(),
        "device": str(device),
        "compiled_planner": fast.get("compiled_planner", False),
        "fused_kernels": fast.get("fused_kernels", False),
        "git_revision": git_revision(),
        **cpu_info(),
        "gpu": _gpu_name(device),
    }


def _gpu_name(device: str | torch.device) -> str | None:
    device = torch.device(device)
    if device.type != "cuda" or not torch.cuda.is_available():
        return None
    return torch.cuda.get_device_name(device)
