"""
The ``sb3_elue/<name>`` ids: their registration, the task families they name (each with its factory's keyword
arguments, read from the factory's signature: the one home of that fact), and the id check that turns a typo into an
error listing the families.

Gymnasium 1.x loads no plugins from package entry points (0.26 to 0.29 did, through the ``gymnasium.envs`` group):
an id resolves once the module that registers it is imported, by ``import sb3_elue`` or by the id's module prefix,
``gym.make("sb3_elue:sb3_elue/PointGoal-v0")`` (gymnasium imports ``sb3_elue``, which registers every id).
"""

import difflib
import importlib
import inspect
import re
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec, load_env_creator, register, registry

from sb3_elue.envs.metaworld import ML1_ENV_NAMES

NAMESPACE = "sb3_elue"
ML1_ENTRY_POINT = "sb3_elue.envs.metaworld:make_ml1"
ML1_FAMILY = f"{NAMESPACE}/ML1-<task>-v3"


def _register(env_id: str, entry_point: str, **kwargs) -> None:
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, kwargs=kwargs, disable_env_checker=True)


def register_envs() -> None:
    """Register every built-in task family (idempotent)."""
    _register("sb3_elue/PointGoal-v0", "sb3_elue.envs.point:make_point_goal")
    _register("sb3_elue/PointRotation-v0", "sb3_elue.envs.point:make_point_rotation")
    # String entry points: metaworld and mujoco are imported only when one of these is made.
    for task_name in ML1_ENV_NAMES:
        # ML1_ENV_NAMES end in "-v3": the id's version
        _register(f"sb3_elue/ML1-{task_name}", ML1_ENTRY_POINT, task_name=task_name)
    _register("sb3_elue/ML10", "sb3_elue.envs.metaworld:make_ml10")
    _register("sb3_elue/ML45", "sb3_elue.envs.metaworld:make_ml45")
    _register("sb3_elue/HalfCheetahVel-v0", "sb3_elue.envs.mujoco:make_half_cheetah_vel")
    _register("sb3_elue/AntFwdBack-v0", "sb3_elue.envs.mujoco:make_ant_fwd_back")
    _register("sb3_elue/HumanoidDir-v0", "sb3_elue.envs.mujoco:make_humanoid_dir")
    _register("sb3_elue/HopperRandParams-v0", "sb3_elue.envs.rand_params:make_rand_params", robot="hopper")
    _register("sb3_elue/Walker2dRandParams-v0", "sb3_elue.envs.rand_params:make_rand_params", robot="walker2d")


@dataclass(frozen=True)
class Family:
    """
    A task family: its ids (one, or one per Meta-World task for ML1) and the factory they make.

    :param name: the id, or ``sb3_elue/ML1-<task>-v3`` for ML1's ids
    :param ids: the registered ids
    :param entry_point: the factory, ``"module:function"`` as registered
    :param fixed: the factory's arguments the registration fixes (ML1's ``task_name``, the rand-params ``robot``)
    """

    name: str
    ids: tuple[str, ...]
    entry_point: str | Callable[..., gym.Env]
    fixed: tuple[str, ...]

    def factory(self) -> Callable[..., gym.Env]:
        """The function the ids make (imports its module, not the simulators)."""
        entry_point = self.entry_point
        return load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point  # type: ignore[return-value]

    def parameters(self) -> list[inspect.Parameter]:
        """The keyword arguments ``gym.make(id, ...)`` takes, with their defaults, from the factory's signature."""
        keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        parameters = inspect.signature(self.factory()).parameters.values()
        return [p for p in parameters if p.kind in keyword and p.name not in self.fixed]


def families() -> list[Family]:
    """Every family registered in the ``sb3_elue`` namespace, in registration order."""
    groups: dict[str, list[EnvSpec]] = {}
    for spec in registry.values():
        if spec.namespace == NAMESPACE:
            name = ML1_FAMILY if spec.entry_point == ML1_ENTRY_POINT else spec.id
            groups.setdefault(name, []).append(spec)
    return [
        Family(name, tuple(s.id for s in specs), specs[0].entry_point, tuple(specs[0].kwargs))  # type: ignore[arg-type]
        for name, specs in groups.items()
    ]


def _name(env_id: str) -> str:
    return env_id.removeprefix(f"{NAMESPACE}/")


def unknown_id_message(env_id: str) -> str:
    """Why ``env_id`` (in the sb3_elue namespace) is not one of ours: the closest id and the families."""
    ids = [spec.id for spec in registry.values() if spec.namespace == NAMESPACE]
    # Compared without the namespace, which every id shares and which would make any name look close.
    close = difflib.get_close_matches(_name(env_id), [_name(i) for i in ids], n=1, cutoff=0.6)
    hint = f" Did you mean '{NAMESPACE}/{close[0]}'?" if close else ""
    names = ", ".join(family.name for family in families())
    return (
        f"Unknown env id {env_id!r}.{hint} The sb3_elue task families are: {names}. "
        "`python -m sb3_elue.envs` lists them with their keyword arguments."
    )


def check_env_id(env_id: str) -> str:
    """
    The registered id that ``env_id`` names, as ``gym.make`` resolves it: a module prefix (``"module:id"``) is
    imported first. An unknown id in the sb3_elue namespace raises gymnasium's ``NameNotFound`` with the closest id
    and the list of families; any other unknown id, gymnasium's own error.

    :param env_id: ``"sb3_elue/PointGoal-v0"``, ``"sb3_elue:sb3_elue/PointGoal-v0"``, or any registered id
    :return: the id without its module prefix
    """
    module, _, plain = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as error:
            raise ModuleNotFoundError(
                f"{env_id!r}: its module prefix {module!r} cannot be imported ({error}). The prefix is the module that "
                "registers the id, e.g. 'sb3_elue:sb3_elue/PointGoal-v0'."
            ) from error
    if plain in registry:
        return plain
    if plain.startswith(f"{NAMESPACE}/"):
        raise gym.error.NameNotFound(unknown_id_message(plain))
    gym.spec(plain)  # raises gymnasium's own error, with its suggestions
    return plain


def _parameter_docs(factory: Callable[..., Any]) -> dict[str, str]:
    """``:param name: text`` of the factory's docstring as plain text (reST roles and literals unmarked)."""
    doc = inspect.getdoc(factory) or ""
    entries = re.findall(r":param (\w+):(.*?)(?=\n:param |\n\n|\Z)", doc, flags=re.DOTALL)
    plain = {name: re.sub(r":\w+:`~?([^`]+)`", r"\1", " ".join(text.split())) for name, text in entries}
    return {name: text.replace("``", "") for name, text in plain.items()}


def _wrapped(items: list[str], width: int = 120) -> list[str]:
    text = ", ".join(items)
    return textwrap.wrap(text, width=width, initial_indent="    ", subsequent_indent="    ", break_on_hyphens=False)


def describe(family: Family, arguments: bool = False) -> str:
    """
    ``family`` as text: its id(s), its factory and its keyword arguments with their defaults.

    :param family: the family
    :param arguments: one line per argument, with its docstring text (else all defaults on a few lines)
    """
    entry_point = family.entry_point if isinstance(family.entry_point, str) else repr(family.entry_point)
    lines = [f"{family.name}  ({entry_point})"]
    if len(family.ids) > 1:
        lines.append(f"  {len(family.ids)} ids, <task> one of:")
        lines += _wrapped([_name(i).removeprefix("ML1-") for i in family.ids])
    parameters = family.parameters()
    if not arguments:
        lines += _wrapped([f"{p.name}={p.default!r}" for p in parameters])
        return "\n".join(lines)
    docs = _parameter_docs(family.factory())
    width = max((len(f"{p.name}={p.default!r}") for p in parameters), default=0)
    lines += [f"    {f'{p.name}={p.default!r}':<{width}}  {docs.get(p.name, '')}".rstrip() for p in parameters]
    return "\n".join(lines)


def find_family(env_id: str) -> Family:
    """The family of a registered sb3_elue id (a module prefix is allowed)."""
    plain = check_env_id(env_id)
    for family in families():
        if plain in family.ids:
            return family
    raise ValueError(f"{plain!r} is registered, but not in the sb3_elue namespace: {unknown_id_message(plain)}")
