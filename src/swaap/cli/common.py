"""What the CLI verbs share: loading a victim with its checksum, the task of a run, a fresh
output folder, and the checks that a dataset or target belongs to the victim."""

from __future__ import annotations

from pathlib import Path

from swaap.utils.rundir import fresh_dir  # noqa: F401 (the verbs import it from here)


def load_victim(name_or_path: str, device: str):
    from swaap.utils.io import sha256_file
    from swaap.worldmodels.registry import load_checkpoint
    from swaap.zoo import resolve_checkpoint

    path = resolve_checkpoint(name_or_path)
    model, info = load_checkpoint(path, device=device)
    info["sha256"] = sha256_file(path)
    return model, info


def task_of(args, info) -> str:
    from swaap.envs import parse_task_name

    task = getattr(args, "task", None) or info.get("task")
    if not task:
        raise SystemExit("error: the checkpoint does not name its task; pass --task")
    return parse_task_name(task)


def target_checkpoint(raw: str) -> Path:
    """The checkpoint of ``--target``: a file, or a finished `swaap stage1` run directory's
    target.pt."""
    path = Path(raw)
    if path.is_dir():
        path = path / "target.pt"
        if not path.exists():
            raise FileNotFoundError(
                f"--target {raw} is a directory without target.pt; pass a checkpoint or a "
                "finished `swaap stage1` run directory"
            )
    if not path.exists():
        raise FileNotFoundError(f"--target {raw}: no such checkpoint")
    return path


def dataset_path(raw: str, what: str) -> Path:
    """The dataset file of a data argument: a dataset file (``.pt`` with its ``.pt.json``
    manifest), or a `swaap poison` output directory (its ``poisoned.pt``)."""
    path = Path(raw)
    if path.is_dir():
        if not (path / "poisoned.pt").exists():
            raise FileNotFoundError(
                f"{what}: {raw} is a directory without poisoned.pt; pass a dataset file (written "
                "by swaap collect / poison) or a finished `swaap poison` output directory"
            )
        path = path / "poisoned.pt"
    if not path.exists():
        raise FileNotFoundError(f"{what}: {raw} is neither a dataset file nor a poison directory")
    return path


def check_victim_data(data, victim, info: dict, task: str | None, what: str) -> None:
    """The checks where a victim meets data: dims (obs, latent, action), the task the data was
    recorded in (another task is refused) and the checkpoint that collected it (another one
    warns: see :meth:`~swaap.data.dataset.TransitionDataset.check_provenance`)."""
    data.check_model(victim, what)
    data.check_provenance(task or info.get("task"), info.get("sha256"), what)


# ---------------------------------------------------------------------------------------- collect
