"""Environment suites, chosen by a task name's prefix (``dmc:walker-walk``); a bare name
(``walker-walk``) is looked up in each suite in turn, as TD-MPC2 tries its suites.

A suite is one module (``envs/dmc.py``, ``envs/gym.py``) plus one :func:`register_suite` call of
a :class:`Suite`: its task names, how to make one environment (an :class:`~swaap.envs.base.Env`),
and each task's episode length and discount. The package's :func:`make_env`,
:func:`parse_task_name`, :func:`episode_length`, :func:`discount` and
:class:`~swaap.envs.batched.BatchedEnv` dispatch through it, so collection, evaluation and
training take any registered suite's tasks.

Built in: ``dmc:`` (the DeepMind Control Suite), ``mw:`` (Meta-World's 50 tasks, TD-MPC2's
``mw-push`` names; ``pip install 'swaap[metaworld]'``), ``myo:`` (MyoSuite's 10 hand tasks,
``myo-reach``; ``pip install 'swaap[myosuite]'``), ``ms:`` (ManiSkill3's cube tasks,
``pick-cube``; ``pip install 'swaap[maniskill]'`` and a Vulkan device), ``pusht:``
(goal-conditioned Push-T from pixels, DINO-WM's semantics; ``pip install 'swaap[pusht]'``), and
``gym:`` (any registered Gymnasium id, e.g. ``gym:Pendulum-v1``; needs
``pip install 'swaap[gym]'``, and is imported only when a ``gym:`` task is used). Gymnasium
ids always carry the prefix: bare names are not looked up there.
"""

from __future__ import annotations

import importlib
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
    """``make(bare_name, seed) -> env``, an :class:`~swaap.envs.base.Env`."""
    episode_length: Callable[[str], int]
    """Agent steps per episode of a task (its time limit)."""
    discount: Callable[[str], float] | None = None
    """The discount γ of a task; None: TD-MPC2's heuristic from the episode length
    (:func:`~swaap.envs.base.default_discount`, 0.99 for DMC)."""
    bare_names: bool = True
    """Whether its tasks are named without the prefix in stored records (DMC's are:
    ``walker-walk``); otherwise the canonical name keeps it (``gym:Pendulum-v1``)."""
    knows: Callable[[str], bool] | None = None
    """Whether a bare name is one of its tasks; None: membership in ``tasks()``. For open
    suites (Gymnasium), whose tasks are whatever is registered when asked."""
    try_bare: bool = True
    """Whether a bare name (no prefix) is looked up in this suite."""
    hint: str | None = None
    """What error messages say about its tasks instead of listing ``tasks()``."""
    success: bool = True
    """Whether its tasks report success (``info["success"]``); DMC's do not, and results of its
    tasks carry no success rate."""
    canonical: Callable[[str], str] | None = None
    """The task's canonical bare name from any accepted spelling (Meta-World: ``push`` after
    ``mw:`` is ``mw-push``); None: names are canonical as given. A bare name (no prefix) is
    looked up only in its canonical spelling."""

    def has(self, bare: str) -> bool:
        return self.knows(bare) if self.knows is not None else bare in self.tasks()

    def canonicalize(self, bare: str) -> str:
        return self.canonical(bare) if self.canonical is not None else bare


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
    return "; ".join(
        f"{s.prefix}: ({s.title}) {s.hint or ', '.join(s.tasks())}" for s in SUITES.values()
    )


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
        if not suite.has(bare):
            raise ValueError(f"Unknown task {name!r}. Known tasks: {_known()}")
        return suite, suite.canonicalize(bare)
    for suite in SUITES.values():  # a bare name: each suite in turn
        if suite.try_bare and suite.has(text) and suite.canonicalize(text) == text:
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


def discount(name: str) -> float:
    """The discount γ of task ``name`` (the suite's, else TD-MPC2's episode-length heuristic)."""
    from swaap.envs.base import default_discount

    suite, bare = resolve(name)
    if suite.discount is not None:
        return float(suite.discount(bare))
    return default_discount(int(suite.episode_length(bare)))


def has_success(name: str) -> bool:
    """Whether task ``name``'s suite reports success (not DMC)."""
    return resolve(name)[0].success


def _lazy(module: str) -> Callable[[], Any]:
    """``swaap.envs.<module>``, imported when first called: a suite's module (and its package,
    Meta-World, MyoSuite, ManiSkill3, Gymnasium) loads only when one of its tasks is used."""
    return lambda: importlib.import_module(f"swaap.envs.{module}")


def _builtin() -> None:
    from swaap.envs import dmc

    gym_suite, mw_suite = _lazy("gym"), _lazy("metaworld")
    myo_suite, ms_suite = _lazy("myosuite"), _lazy("maniskill")
    pusht_suite = _lazy("pusht")

    register_suite(
        Suite(
            prefix="dmc",
            title="DeepMind Control",
            tasks=lambda: tuple(dmc.DMC_TASKS),
            make=lambda bare, seed: dmc.DMCEnv(bare, seed=seed),
            episode_length=lambda bare: dmc.DMCEnv.episode_length,
            success=False,
        )
    )

    register_suite(
        Suite(
            prefix="mw",
            title="Meta-World",
            tasks=lambda: mw_suite().MW_TASKS,
            make=lambda bare, seed: mw_suite().MetaWorldEnv(bare, seed=seed),
            episode_length=lambda bare: mw_suite().EPISODE_LENGTH,
            knows=lambda bare: mw_suite().is_task(bare),
            canonical=lambda bare: mw_suite().canonical(bare),
            hint="mw-<MT50 task> or mw:<task>, e.g. mw-drawer-close (needs swaap[metaworld])",
        )
    )

    register_suite(
        Suite(
            prefix="myo",
            title="MyoSuite",
            tasks=lambda: myo_suite().MYO_TASKS,
            make=lambda bare, seed: myo_suite().MyoSuiteEnv(bare, seed=seed),
            episode_length=lambda bare: myo_suite().EPISODE_LENGTH,
            knows=lambda bare: myo_suite().is_task(bare),
            canonical=lambda bare: myo_suite().canonical(bare),
        )
    )

    register_suite(
        Suite(
            prefix="ms",
            title="ManiSkill3",
            tasks=lambda: ms_suite().MS_TASKS,
            make=lambda bare, seed: ms_suite().ManiSkillEnv(bare, seed=seed),
            episode_length=lambda bare: ms_suite().EPISODE_LENGTH,
            knows=lambda bare: ms_suite().is_task(bare),
            hint="pick-cube, push-cube, stack-cube (ManiSkill3 has no lift-cube; needs "
            "swaap[maniskill] and a Vulkan device)",
        )
    )

    register_suite(
        Suite(
            prefix="pusht",
            title="Push-T (goal-conditioned, pixels)",
            tasks=lambda: ("pusht", "pusht-32", "pusht-224-h3"),
            make=lambda bare, seed: pusht_suite().PushTEnv(bare, seed=seed),
            episode_length=lambda bare: pusht_suite().EPISODE_LENGTH,
            knows=lambda bare: pusht_suite().is_task(bare),
            hint="pusht (64-px frames), pusht-N (N-px frames), pusht-N-hK (K frames of "
            "history); needs swaap[pusht]",
        )
    )

    register_suite(
        Suite(
            prefix="gym",
            title="Gymnasium",
            tasks=lambda: gym_suite().registered_ids(),
            make=lambda bare, seed: gym_suite().GymEnv(bare, seed=seed),
            episode_length=lambda bare: gym_suite().max_episode_steps(bare),
            bare_names=False,
            knows=lambda bare: gym_suite().is_registered(bare),
            try_bare=False,
            hint="any registered Gymnasium id with a time limit, e.g. gym:Pendulum-v1",
        )
    )


_builtin()
