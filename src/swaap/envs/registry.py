"""Environment suites, chosen by a task name's prefix (``dmc:walker-walk``); a bare name
(``walker-walk``) is looked up in each suite in turn, as TD-MPC2 tries its suites.

A suite is one module (``envs/dmc.py``) plus one :func:`register_suite` call of a
:class:`Suite`: its task names, how to make one environment, and each task's episode length. The
package's :func:`make_env`, :func:`parse_task_name`, :func:`episode_length` and
:class:`~swaap.envs.dmc.BatchedEnv` dispatch through it, so collection, evaluation and training
take any registered suite's tasks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Suite:
    """One benchmark suite."""

    prefix: str
    """Name prefix without the colon (``dmc``)."""
    title: str
    """What it is (error messages list it)."""
    tasks: Callable[[], Sequence[str]]
    """The bare task names it knows."""
    make: Callable[[str, int], Any]
    """``make(bare_name, seed) -> env`` (``reset``, ``step``, ``obs_dim``, ``action_dim``,
    ``episode_length``, ``rand_act``, ``get_state`` / ``set_state``, ``close``)."""
    episode_length: Callable[[str], int]
    """Agent steps per episode of a task."""
    bare_names: bool = True
    """Whether its tasks are named without the prefix in stored records (DMC's are:
    ``walker-walk``); otherwise the canonical name keeps it (``mw:push``)."""


SUITES: dict[str, Suite] = {}


def register_suite(suite: Suite) -> Suite:
    """Add ``suite`` (a prefix already taken is refused)."""
    if suite.prefix in SUITES:
        raise ValueError(f"a suite with prefix {suite.prefix!r} is already registered")
    SUITES[suite.prefix] = suite
    return suite


def unregister_suite(prefix: str) -> None:
    SUITES.pop(prefix, None)


def _known() -> str:
    return "; ".join(f"{s.prefix}: ({s.title}) {', '.join(s.tasks())}" for s in SUITES.values())


def resolve(name: str) -> tuple[Suite, str]:
    """(suite, bare task name) of ``name``; an unknown prefix or task lists what is known."""
    if not isinstance(name, str):
        raise TypeError(f"task name must be a str, got {type(name).__name__}")
    text = name.strip()
    if ":" in text:
        prefix, bare = text.split(":", 1)
        if prefix not in SUITES:
            raise ValueError(
                f"Unknown environment prefix {prefix + ':'!r} in task {name!r}; known prefixes: "
                f"{', '.join(p + ':' for p in SUITES)}. Known tasks: {_known()}"
            )
        suite = SUITES[prefix]
        if bare not in suite.tasks():
            raise ValueError(f"Unknown task {name!r}. Known tasks: {_known()}")
        return suite, bare
    for suite in SUITES.values():  # a bare name: each suite in turn
        if text in suite.tasks():
            return suite, text
    raise ValueError(f"Unknown task {name!r}. Known tasks: {_known()}")


def parse_task_name(name: str) -> str:
    """The canonical name of a task: bare for suites stored bare (DMC: ``walker-walk``),
    ``prefix:task`` otherwise."""
    suite, bare = resolve(name)
    return bare if suite.bare_names else f"{suite.prefix}:{bare}"


def make_env(name: str, seed: int = 0) -> Any:
    """One environment of task ``name`` (any registered suite)."""
    suite, bare = resolve(name)
    return suite.make(bare, seed)


def episode_length(name: str) -> int:
    """Agent steps per episode of task ``name``."""
    suite, bare = resolve(name)
    return int(suite.episode_length(bare))


def _builtin() -> None:
    from swaap.envs import dmc

    register_suite(
        Suite(
            prefix="dmc",
            title="DeepMind Control",
            tasks=lambda: tuple(dmc.DMC_TASKS),
            make=lambda bare, seed: dmc.DMCEnv(bare, seed=seed),
            episode_length=lambda bare: dmc.DMCEnv.episode_length,
        )
    )


_builtin()
