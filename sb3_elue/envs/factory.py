"""
The one factory helper of the task families: the keyword arguments every family's factory takes (their order,
defaults and descriptions, written here once), the signature and docstring each factory shows (``help()``,
``python -m sb3_elue.envs``), and the MetaTaskEnv the factory builds.

A factory is a build function decorated with :func:`task_family`. The function takes a :class:`FactoryArgs` (the
shared arguments, the split checked) and the family's own keyword arguments; its docstring describes those, and the
shared arguments whose description differs for the family::

    @task_family(max_episode_steps=100, split_sizes=(40, 10))
    def make_my_family(args: FactoryArgs, hard: bool = False) -> MetaTaskEnv:
        \"""
        ``sb3_elue/MyFamily-v0``: what its tasks are.

        :param hard: the hard variant
        \"""
        tasks = args.drawn_tasks(my_family_tasks, "MyFamily")
        env = MyFamilyEnv(tasks[0], hard, args.max_episode_steps, **args.render_settings("MyFamily"))
        return args.meta_env(env, tasks)

``make_my_family`` then takes ``split, num_tasks, episodes_per_task, seed, task_seed, hard, max_episode_steps,
task_sampling, num_train_tasks, num_test_tasks, render_mode, width, height``, positionally or by keyword.
"""

import inspect
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from sb3_elue.envs.meta_env import MetaTaskEnv, TaskSampling
from sb3_elue.envs.rendering import DEFAULT_SIZE, render_settings
from sb3_elue.envs.splits import check_split, take_tasks

Factory = Callable[..., MetaTaskEnv]


class SharedArgument(NamedTuple):
    """A keyword argument every factory takes: the order of ``SHARED_ARGUMENTS`` is the order factories take them in."""

    name: str
    annotation: Any
    default: Any  # FAMILY_DEFAULT: each family gives its own (task_family's arguments)
    doc: str  # for families whose docstrings do not describe it


FAMILY_DEFAULT = object()
SPLIT_SIZES = ("num_train_tasks", "num_test_tasks")  # taken only by the families that draw their tasks
SHARED_ARGUMENTS = (
    SharedArgument("split", str, "train", '"train" or "test"'),
    SharedArgument("num_tasks", int | None, FAMILY_DEFAULT, "how many of the split's tasks to use (default: all of them)"),
    SharedArgument("episodes_per_task", int, 2, "episodes per trial"),
    SharedArgument("seed", int | None, None, "task-sampler seed"),
    SharedArgument("task_seed", int, 0, "seed of the benchmark's task draw"),
    SharedArgument("max_episode_steps", int, FAMILY_DEFAULT, "episode length"),
    SharedArgument("task_sampling", TaskSampling, "uniform", '"uniform" or "cycle"'),
    SharedArgument("num_train_tasks", int, FAMILY_DEFAULT, "size of the train split"),
    SharedArgument("num_test_tasks", int, FAMILY_DEFAULT, "size of the test split"),
    SharedArgument(
        "render_mode",
        str | None,
        None,
        'None, ``"rgb_array"`` (``render()`` returns frames) or ``"human"`` (MuJoCo\'s window)',
    ),
    SharedArgument("width", int, DEFAULT_SIZE, "frame width, pixels"),
    SharedArgument("height", int, DEFAULT_SIZE, "frame height, pixels"),
)


@dataclass(frozen=True)
class FactoryArgs:
    """
    The keyword arguments every family's factory takes, as its build function gets them (descriptions in
    ``SHARED_ARGUMENTS``). ``num_train_tasks`` and ``num_test_tasks`` are None for families whose task lists are given,
    not drawn.
    """

    split: str
    num_tasks: int | None
    episodes_per_task: int
    seed: int | None
    task_seed: int
    max_episode_steps: int
    task_sampling: TaskSampling
    num_train_tasks: int | None
    num_test_tasks: int | None
    render_mode: str | None
    width: int
    height: int

    def __post_init__(self):
        check_split(self.split)

    def take(self, tasks: Sequence[Any], family: str) -> list[Any]:
        """The first ``num_tasks`` of the split's ``tasks`` (all when None), with a clear error when there are fewer."""
        return take_tasks(tasks, self.num_tasks, family, self.split)

    def drawn_tasks(self, draw: Callable[[int, int], Sequence[Any] | np.ndarray], family: str) -> list[Any]:
        """
        The split's tasks of a family that draws them: train and test are drawn together, ``draw(num_train_tasks +
        num_test_tasks, task_seed)``, so that they never overlap; then the first ``num_tasks`` of the split.
        """
        if self.num_train_tasks is None or self.num_test_tasks is None:
            raise TypeError(f"{family} draws its tasks: declare it with task_family(split_sizes=(train, test)).")
        drawn = draw(self.num_train_tasks + self.num_test_tasks, self.task_seed)
        pool = drawn[: self.num_train_tasks] if self.split == "train" else drawn[self.num_train_tasks :]
        return self.take(list(pool), family)

    def render_settings(self, family: str) -> dict[str, Any]:
        """``render_mode``, ``width`` and ``height`` for a MuJoCo env, checked (``rendering.render_settings``)."""
        return render_settings(self.render_mode, self.width, self.height, family)

    def meta_env(self, env: gym.Env, tasks: Sequence[Any]) -> MetaTaskEnv:
        """``env`` as the family's MetaTaskEnv over the split's ``tasks``."""
        return MetaTaskEnv(
            env,
            tasks,
            episodes_per_task=self.episodes_per_task,
            seed=self.seed,
            task_sampling=self.task_sampling,
            split=self.split,
            task_draw=self.task_draw(),
        )

    def task_draw(self) -> dict[str, int] | None:
        """What fixes a drawing family's two splits (``drawn_tasks``); None for a family whose task lists are given."""
        if self.num_train_tasks is None or self.num_test_tasks is None:
            return None
        return {"num_train_tasks": self.num_train_tasks, "num_test_tasks": self.num_test_tasks, "task_seed": self.task_seed}


def _shared_parameters(family_defaults: dict[str, Any]) -> list[inspect.Parameter]:
    """The shared arguments as parameters, the family's defaults filled in; the split sizes only where it has them."""
    return [
        inspect.Parameter(
            argument.name,
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            default=family_defaults[argument.name] if argument.default is FAMILY_DEFAULT else argument.default,
            annotation=argument.annotation,
        )
        for argument in SHARED_ARGUMENTS
        if argument.name in family_defaults or argument.default is not FAMILY_DEFAULT
    ]


def _docstring(build: Factory, parameters: Sequence[inspect.Parameter], docs: Mapping[str, str]) -> str:
    """
    The factory's docstring: the build function's text, then every argument in signature order, described as the
    build function describes it, else as ``docs`` does, else as ``SHARED_ARGUMENTS`` does.
    """
    doc = inspect.cleandoc(build.__doc__ or "")
    entries = list(re.finditer(r"^:param (\w+): (.*?)(?=^:param |\Z)", doc, flags=re.MULTILINE | re.DOTALL))
    summary = doc[: entries[0].start()] if entries else doc
    own = {entry[1]: entry[2].rstrip() for entry in entries}
    shared = {**{argument.name: argument.doc for argument in SHARED_ARGUMENTS}, **docs}
    names = [p.name for p in parameters]
    if unknown := set(own) - set(names):
        raise TypeError(f"{build.__name__} describes arguments it does not take: {sorted(unknown)}.")
    if undocumented := [name for name in names if name not in own and name not in shared]:
        raise TypeError(f"{build.__name__}: describe its own arguments {undocumented} in its docstring (:param name: ...).")
    described = "\n".join(f":param {name}: {own.get(name, shared.get(name))}" for name in names)
    return f"{summary.rstrip()}\n\n{described}"


def task_family(
    *,
    max_episode_steps: int,
    num_tasks: int | None = None,
    split_sizes: tuple[int, int] | None = None,
    first: Sequence[str] = (),
    after: str = "task_seed",
    docs: Mapping[str, str] | None = None,
) -> Callable[[Factory], Factory]:
    """
    Make a family's build function its factory (see the module's docstring): a function that takes the family's own
    arguments and the shared ones (``SHARED_ARGUMENTS``), positionally or by keyword, and calls the build function
    with a :class:`FactoryArgs` of the shared ones and its own by keyword. ``inspect.signature`` and ``help()`` show
    the full signature, with the defaults given here.

    :param max_episode_steps: the family's default episode length
    :param num_tasks: the default number of the split's tasks to use (None: all of them)
    :param split_sizes: the default sizes of the train and test splits, for a family that draws its tasks
        (:meth:`FactoryArgs.drawn_tasks`; its factory takes them as ``num_train_tasks`` and ``num_test_tasks``);
        None for a family whose task lists are given
    :param first: the build function's own arguments that come before the shared ones (e.g. ML1's ``task_name``)
    :param after: the shared argument that the build function's other own arguments follow
    :param docs: descriptions of arguments that a group of families shares (e.g. Meta-World's ``camera_name``), for
        the build functions that do not describe them
    """
    family_defaults: dict[str, Any] = {"max_episode_steps": max_episode_steps, "num_tasks": num_tasks}
    if split_sizes is not None:
        family_defaults.update(zip(SPLIT_SIZES, split_sizes, strict=True))
    shared = _shared_parameters(family_defaults)
    at = 1 + [p.name for p in shared].index(after)

    def decorate(build: Factory) -> Factory:
        args_parameter, *own = inspect.signature(build).parameters.values()
        if args_parameter.annotation is not FactoryArgs:
            raise TypeError(f"{build.__name__}'s first argument is the shared arguments, annotated as FactoryArgs.")
        if missing := set(first) - {p.name for p in own}:
            raise TypeError(f"{build.__name__} has no arguments {sorted(missing)} to put first.")
        leading = [p for p in own if p.name in first]
        parameters = [*leading, *shared[:at], *(p for p in own if p.name not in first), *shared[at:]]
        # One kind for all: every factory takes every argument positionally or by keyword.
        signature = inspect.Signature(
            [p.replace(kind=inspect.Parameter.POSITIONAL_OR_KEYWORD) for p in parameters], return_annotation=MetaTaskEnv
        )

        def factory(*args: Any, **kwargs: Any) -> MetaTaskEnv:
            try:
                values = signature.bind(*args, **kwargs)
            except TypeError as error:  # bind's message does not name the function, as a plain function's would
                raise TypeError(f"{build.__name__}() {error}") from None
            values.apply_defaults()
            own_values = dict(values.arguments)
            common = {p.name: own_values.pop(p.name) for p in shared}
            common.update({name: common.get(name) for name in SPLIT_SIZES})
            return build(FactoryArgs(**common), **own_values)

        factory.__name__, factory.__qualname__, factory.__module__ = build.__name__, build.__qualname__, build.__module__
        factory.__doc__ = _docstring(build, parameters, docs or {})
        factory.__signature__ = signature  # type: ignore[attr-defined]
        return factory

    return decorate
