"""The ids of the task families: gymnasium's module prefix, the listing (python -m sb3_elue.envs), unknown ids."""

import inspect
import json
import subprocess
import sys

import gymnasium as gym
import pytest
from env_ids import METAWORLD_IDS, NON_METAWORLD_IDS

import sb3_elue  # noqa: F401  (registers the ids)
from sb3_elue.envs import CONTRACT_KEYS, OBSERVATION_KEY, check_env_id, families, make_meta_vec_env
from sb3_elue.envs.__main__ import main as list_families
from sb3_elue.envs.point import make_point_rotation
from sb3_elue.envs.registry import _parameter_docs

# Run in a fresh interpreter that never imports sb3_elue: gymnasium imports it for the "sb3_elue:" prefix.
MODULE_PREFIX_SCRIPT = f"""
import json, sys
import gymnasium as gym
from stable_baselines3.common.env_util import make_vec_env
result = {{"imported_before": "sb3_elue" in sys.modules, "made": {{}}, "factory_reached": {{}}}}
for env_id in {NON_METAWORLD_IDS!r}:
    env = gym.make("sb3_elue:" + env_id, num_tasks=1, max_episode_steps=3)
    result["made"][env_id] = [type(env.unwrapped).__name__, sorted(env.reset(seed=0)[0])]
for env_id in {METAWORLD_IDS!r}:
    # Building the benchmarks takes seconds (ML45: 30 s); the factory's own split check shows the id resolved to it.
    try:
        gym.make("sb3_elue:" + env_id, split="neither")
    except ValueError as error:
        result["factory_reached"][env_id] = "split must be one of" in str(error)
vec_env = make_vec_env("sb3_elue:sb3_elue/PointGoal-v0", n_envs=2, seed=0)
result["vec_obs"] = list(vec_env.reset()["observation"].shape)
print(json.dumps(result))
"""


def test_module_prefix_makes_every_family_without_importing_sb3_elue():
    """Gymnasium 1.x has no entry-point plugins: "sb3_elue:<id>" is how an id resolves without `import sb3_elue`."""
    output = subprocess.run([sys.executable, "-c", MODULE_PREFIX_SCRIPT], capture_output=True, text=True, check=True)
    result = json.loads(output.stdout.strip().splitlines()[-1])
    assert not result["imported_before"]
    assert result["made"] == {env_id: ["MetaTaskEnv", sorted(CONTRACT_KEYS)] for env_id in NON_METAWORLD_IDS}
    assert result["factory_reached"] == dict.fromkeys(METAWORLD_IDS, True)
    assert result["vec_obs"] == [2, 2]


def test_make_meta_vec_env_takes_the_module_prefix():
    vec_env = make_meta_vec_env("sb3_elue:sb3_elue/PointGoal-v0", n_envs=2, seed=0, max_episode_steps=30)
    assert vec_env.reset()[OBSERVATION_KEY].shape == (2, 2)
    assert vec_env.envs[0].unwrapped.env.max_episode_steps == 30  # still reaches the factory, not a TimeLimit
    vec_env.close()


def test_unknown_id_lists_the_families_and_the_closest_id():
    with pytest.raises(gym.error.NameNotFound, match="Did you mean 'sb3_elue/PointGoal-v0'") as error:
        make_meta_vec_env("sb3_elue/PointGoals-v0")
    message = str(error.value)
    assert all(family.name in message for family in families()) and "python -m sb3_elue.envs" in message
    with pytest.raises(gym.error.NameNotFound, match="Did you mean 'sb3_elue/ML1-pick-place-v3'"):
        check_env_id("sb3_elue/ML1-pick-plce-v3")
    with pytest.raises(gym.error.NameNotFound, match="task families are") as far_off:
        check_env_id("sb3_elue/Cartpole-v1")
    assert "Did you mean" not in str(far_off.value)  # no close id, no guess
    with pytest.raises(gym.error.NameNotFound, match="doesn't exist"):  # gym.make itself keeps gymnasium's error
        gym.make("sb3_elue/PointGoals-v0")


def test_check_env_id_resolves_prefixes_and_leaves_other_ids_to_gymnasium():
    assert check_env_id("sb3_elue:sb3_elue/PointGoal-v0") == "sb3_elue/PointGoal-v0"
    assert check_env_id("CartPole-v1") == "CartPole-v1"
    with pytest.raises(gym.error.Error):
        check_env_id("CartPol-v1")
    with pytest.raises(ModuleNotFoundError, match="module prefix 'sb3_elu'"):
        check_env_id("sb3_elu:sb3_elue/PointGoal-v0")


def test_listing_shows_every_id_with_the_factory_defaults(capsys):
    assert list_families([]) == 0
    listing = capsys.readouterr().out
    ids = [spec.id for spec in gym.registry.values() if spec.namespace == "sb3_elue"]
    assert len(ids) == 59
    for env_id in ids:
        assert env_id in listing or env_id.removeprefix("sb3_elue/ML1-") in listing
    point_goal = listing.split("sb3_elue/PointGoal-v0")[1].split("\n\n")[0]
    for default in ("episodes_per_task=2", "sparse=False", "max_episode_steps=20", "num_test_tasks=24", "render_mode=None"):
        assert default in point_goal
    ml1 = listing.split("sb3_elue/ML1-<task>-v3")[1].split("\n\n")[0]
    assert "num_tasks=20" in ml1 and "camera_name='corner2'" in ml1
    assert "task_name" not in listing and "robot=" not in listing  # fixed by the registration, not arguments


def test_listing_of_one_id_describes_its_arguments(capsys):
    assert list_families(["sb3_elue/HopperRandParams-v0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("sb3_elue/HopperRandParams-v0")
    assert "    num_test_tasks=10        size of the test split (PEARL's 10)" in lines  # default and :param: text
    assert list_families(["sb3_elue/PointGoals-v0"]) == 2
    assert "Did you mean 'sb3_elue/PointGoal-v0'" in capsys.readouterr().err


def test_every_factory_describes_every_argument():
    """The factories' docstrings are written by task_family from the shared descriptions and the family's own."""
    for family in families():
        docs = _parameter_docs(family.factory())
        assert all(docs.get(p.name) for p in family.parameters()), family.name
        assert set(docs) == set(inspect.signature(family.factory()).parameters), family.name
    assert _parameter_docs(make_point_rotation)["task_seed"] == "seed of the benchmark's angle draw"
