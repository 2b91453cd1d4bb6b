"""The task registry: ``get(name)`` -> the task's :class:`~diffdef_jax.sim.tasks.base.Task`.

Each task is one module here (``retraction``, ``packaging``) that ends with ``TASK = Task(...)``;
adding a task means adding a module, registering it in ``_TASKS`` and giving it a gin file
(``configs/tasks/NAME.gin``). Nothing outside this package compares task names.
"""

from diffdef_jax.sim.tasks import packaging, retraction
from diffdef_jax.sim.tasks.base import Task

_TASKS: dict[str, Task] = {t.name: t for t in (retraction.TASK, packaging.TASK)}


def names() -> tuple[str, ...]:
    """The registered task names."""
    return tuple(_TASKS)


def get(task: str | Task) -> Task:
    """The task called ``task`` (a Task passes through); unknown name -> ValueError."""
    if isinstance(task, Task):
        return task
    try:
        return _TASKS[task]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {task!r}; expected one of {names()}") from None


def build_scene(task: str | Task, cfg=None):
    """Build the scene of ``task`` from ``cfg`` (None: its gin-configured default config)."""
    return get(task).build(cfg)


__all__ = ["Task", "build_scene", "get", "names", "packaging", "retraction"]
