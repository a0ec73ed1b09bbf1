"""
Checkpoints that survive crashes and resume a run: atomic writes, a version stamp and the RNG states in every model
zip, a replay buffer that holds every step taken, and clear errors for files that cannot be loaded.

ELUE and PEARL both use :class:`CheckpointMixin` (through ``MetaOffPolicyAlgorithm``), so that every sb3_elue zip
has the same format and the same guarantees (``docs/algorithm.md``, "Checkpoints, resume and determinism"); a new
off-policy algorithm of this package gets them by subclassing ``MetaOffPolicyAlgorithm``.
"""

import base64
import io
import json
import os
import pathlib
import pickle
import random
import uuid
import zipfile
import zlib
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_elue.common.buffers import MultiTaskReplayBuffer

# Not a *.pth name: SB3's load_from_zip_file would take any .pth entry for a state dict of the model.
METADATA_NAME = "sb3_elue.json"
# Bump when this version writes zips that older versions cannot read; they then refuse them with a clear error.
FORMAT_VERSION = 1

SelfCheckpointMixin = TypeVar("SelfCheckpointMixin", bound="CheckpointMixin")


VERSION_FILE = pathlib.Path(__file__).resolve().parents[1] / "version.txt"


def installed_version() -> str:
    """The version of sb3_elue (``sb3_elue.__version__``), from ``sb3_elue/version.txt``."""
    return VERSION_FILE.read_text().strip()


def atomic_write(path: str | pathlib.Path, write: Callable[[io.BufferedIOBase], None], suffix: str) -> pathlib.Path:
    """
    Write a file so that a crash or a kill at any moment leaves either the previous file or the complete new one:
    ``write`` fills a temporary file in the same folder (same file system, so the rename is atomic), which is flushed
    to disk and then renamed over the target with ``os.replace``. A process killed mid-write leaves the previous file
    and a hidden ``.<name>.<random>.tmp`` beside it.

    :param path: the target; as with SB3's ``open_path``, ``.<suffix>`` is appended when it has no suffix and missing
        parent folders are created
    :param write: writes the content into the open file (readable, writable and seekable)
    :param suffix: suffix added to a path without one, e.g. ``"zip"``
    :return: the path written
    """
    target = pathlib.Path(path)
    if target.suffix == "":
        target = pathlib.Path(f"{target}.{suffix}")
    if target.is_dir():
        raise IsADirectoryError(f"Cannot save to {target}: it is a folder. Pass a file path, e.g. {target / 'model'}.")
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(temporary, "xb+") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    if os.name == "posix":  # make the rename itself durable (a folder cannot be opened for fsync on Windows)
        folder = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    return target


# --------------------------------------------------------------------------------------------------------- RNG states
def _encode_tensor(tensor: th.Tensor) -> str:
    return base64.b64encode(tensor.numpy().tobytes()).decode("ascii")


def _decode_tensor(text: str) -> th.Tensor:
    return th.from_numpy(np.frombuffer(base64.b64decode(text), dtype=np.uint8).copy())


def get_rng_state(action_space: spaces.Space) -> dict[str, Any]:
    """
    The states of every RNG that SB3's ``set_random_seed`` seeds, as plain JSON: python's, numpy's global one,
    torch's (CPU, and CUDA once initialised) and the action space's (warm-up actions are sampled from it).

    :param action_space: the algorithm's action space
    """
    numpy_state = np.random.get_state(legacy=False)
    version, internal, gauss = random.getstate()
    state: dict[str, Any] = {
        "python": [version, list(internal), gauss],
        "numpy": {**numpy_state, "state": {**numpy_state["state"], "key": numpy_state["state"]["key"].tolist()}},
        "torch": _encode_tensor(th.get_rng_state()),
        "action_space": action_space.np_random.bit_generator.state,
    }
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = [_encode_tensor(s) for s in th.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any], action_space: spaces.Space) -> None:
    """
    Restore the states returned by :func:`get_rng_state`.

    :param state: the states
    :param action_space: the action space whose generator is restored
    """
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy_state = state["numpy"]
    np.random.set_state(
        {**numpy_state, "state": {**numpy_state["state"], "key": np.asarray(numpy_state["state"]["key"], np.uint32)}}
    )
    th.set_rng_state(_decode_tensor(state["torch"]))
    if "cuda" in state and th.cuda.is_available() and th.cuda.device_count() == len(state["cuda"]):
        th.cuda.set_rng_state_all([_decode_tensor(s) for s in state["cuda"]])
    action_space.np_random.bit_generator.state = state["action_space"]


# ------------------------------------------------------------------------------------------------------- loading zips
def _not_a_complete_zip(path: Any, error: Exception | str) -> ValueError:
    return ValueError(
        f"{path} is not a complete model zip ({error}): it is truncated or corrupt (an interrupted copy or download, "
        "a full disk, or a save by a version without atomic writes), or it is not a saved model. Load an earlier "
        "checkpoint."
    )


def _read_model_entries(path: str | pathlib.Path | io.BufferedIOBase) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """
    The metadata of a complete model zip (None before metadata existed) and, for such an old zip, SB3's data entry
    as JSON (nothing in it unpickled); an open file is rewound.
    """
    file = open_path(path, "r", suffix="zip")
    start = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            bad_entry = archive.testzip()  # reads every entry and checks its CRC
            if bad_entry is not None:
                raise _not_a_complete_zip(path, f"entry {bad_entry!r} fails its CRC check")
            names = archive.namelist()
            # A zip cut short can still open: torch.save's entries are zips themselves, and the reader may find the
            # end record of one of them. SB3's own "data" entry is what a complete model zip always has.
            if "data" not in names:
                raise _not_a_complete_zip(path, "it has no 'data' entry")
            metadata = json.loads(archive.read(METADATA_NAME)) if METADATA_NAME in names else None
            # SB3's data is JSON too: the policy class is pickled in it, but its module is stored beside in plain text.
            data = json.loads(archive.read("data")) if metadata is None else {}
    except (zipfile.BadZipFile, zlib.error, EOFError, json.JSONDecodeError) as error:
        raise _not_a_complete_zip(path, error) from error
    finally:
        if isinstance(path, str | pathlib.Path):
            file.close()
        else:
            file.seek(start)
    return metadata, data


def saved_algorithm_name(path: str | pathlib.Path | io.BufferedIOBase) -> str:
    """
    The name of the algorithm that saved ``path`` ("ELUE", "PEARL", ...), for loaders that accept several.

    :param path: a model zip of this package
    """
    metadata, data = _read_model_entries(path)
    if metadata is not None:
        return str(metadata["algorithm"])
    policy_module = str(data.get("policy_class", {}).get("__module__", ""))  # a zip from before metadata existed
    return policy_module.split(".")[1].upper() if policy_module.startswith("sb3_elue.") else policy_module


def saved_train_task_draw(path: str | pathlib.Path) -> dict[str, int] | None:
    """
    The task draw a model zip of this package meta-trained on (``train_task_draw``; None for a family whose task
    lists are given, or a zip from before it was recorded), read from SB3's JSON data entry without loading the model.

    :param path: a model zip
    """
    _read_model_entries(path)  # a clear error for a file that is not a complete model zip
    with zipfile.ZipFile(open_path(path, "r", suffix="zip")) as archive:
        draw = json.loads(archive.read("data")).get("train_task_draw")
    return None if draw is None else {key: int(value) for key, value in draw.items()}


def read_metadata(path: str | pathlib.Path | io.BufferedIOBase, algorithm: type) -> dict[str, Any] | None:
    """
    Check that ``path`` is a complete model zip of ``algorithm`` that this version of sb3_elue can read, before
    anything in it is unpickled, and return its metadata (None for an sb3_elue zip written before metadata existed).

    :param path: the zip (SB3's lookup: ``path``, then ``path.zip``), or an open binary file, which is rewound
    :param algorithm: the class whose ``load`` reads it
    :return: format and sb3_elue versions, algorithm name and RNG states
    """
    metadata, data = _read_model_entries(path)
    if metadata is None:
        policy_module = str(data.get("policy_class", {}).get("__module__", ""))
        package = algorithm.__module__.rsplit(".", 1)[0]  # e.g. sb3_elue.elue
        if policy_module.startswith(f"{package}."):
            return None
        raise ValueError(
            f"{path} was not saved by {algorithm.__name__}: it holds a Stable-Baselines3 model whose policy is defined "
            f"in {policy_module or 'an unknown module'}. Load it with the algorithm that saved it (e.g. "
            "stable_baselines3.SAC.load for stable_baselines3.sac.policies)."
        )
    if metadata["format_version"] > FORMAT_VERSION:
        raise ValueError(
            f"{path} was saved by sb3_elue {metadata['sb3_elue_version']} in checkpoint format "
            f"{metadata['format_version']}; the installed sb3_elue {installed_version()} reads formats up to "
            f"{FORMAT_VERSION}. Upgrade sb3_elue (pip install -U sb3-elue) to load it."
        )
    if metadata["algorithm"] not in {cls.__name__ for cls in algorithm.__mro__}:
        raise ValueError(
            f"{path} was saved by {metadata['algorithm']}, not {algorithm.__name__}: load it with "
            f"{metadata['algorithm']}.load."
        )
    return metadata


class _StoreTransitionFirst(BaseCallback):
    """
    Stores the step's transitions before the other callbacks run. SB3 calls the callbacks between ``env.step`` and
    storing, so a ``CheckpointCallback`` would save a replay buffer without the last step, and a callback that stops
    training would leave ``_last_obs`` one step behind the env.
    """

    model: "CheckpointMixin"

    def _on_step(self) -> bool:
        self.model._store_transition(
            self.locals["replay_buffer"],
            self.locals["buffer_actions"],
            self.locals["new_obs"],
            self.locals["rewards"],
            self.locals["dones"],
            self.locals["infos"],
        )
        self.model._transition_stored = True
        return True


class CheckpointMixin(OffPolicyAlgorithm):
    """
    Saving and resuming for an off-policy algorithm (ELUE's and PEARL's, through ``MetaOffPolicyAlgorithm``).

    - ``save`` and ``save_replay_buffer`` write atomically (:func:`atomic_write`): a killed process leaves the
      previous file, never a truncated one.
    - Every model zip holds ``sb3_elue.json`` (plain JSON, see :func:`read_metadata`): checkpoint format,
      sb3_elue version, algorithm and RNG states. ``load`` checks it before unpickling anything: a zip that is
      truncated, of another algorithm or of a newer format fails with an error that says so.
    - ``load`` of a seeded model restores the saved RNG states where SB3 reseeds with the model's seed, so a
      resumed run draws the numbers the uninterrupted one would have.
    - A step's transitions are stored before the callbacks run: a checkpoint written at step N holds N steps.
      Storing also sets ``_last_episode_starts`` to the step's ``dones`` (SB3's OffPolicyAlgorithm never updates
      it): the next observation starts an episode where this step ended one, for the policies that read
      ``episode_start``.
    - ``load_replay_buffer`` names a truncated file or a buffer of the wrong class.
    """

    # True between the early store by _StoreTransitionFirst and SB3's own _store_transition call of the same step
    _transition_stored: bool = False

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """
        SB3's ``save``, atomic, with ``sb3_elue.json`` added to the zip.

        :param path: the zip (``.zip`` added when it has no suffix) or an open binary file
        :param exclude: names of attributes not to save, in addition to the default ones
        :param include: names of attributes to save even if excluded by default
        """
        metadata = {
            "format_version": FORMAT_VERSION,
            "sb3_elue_version": installed_version(),
            "algorithm": type(self).__name__,
            "rng": get_rng_state(self.action_space),
        }
        sb3_save = super().save

        def write(file: io.BufferedIOBase) -> None:
            sb3_save(file, exclude, include)
            with zipfile.ZipFile(file, mode="a") as archive:  # type: ignore[arg-type]
                archive.writestr(METADATA_NAME, json.dumps(metadata))

        if isinstance(path, str | pathlib.Path):
            atomic_write(path, write, suffix="zip")
        else:
            in_memory = io.BytesIO()  # zipfile's append mode reads the archive back; a caller's file may be write-only
            write(in_memory)
            path.write(in_memory.getvalue())

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        SB3's ``save_replay_buffer``, atomic.

        :param path: the pickle (``.pkl`` added when it has no suffix) or an open binary file
        """
        if isinstance(path, str | pathlib.Path):
            atomic_write(path, super().save_replay_buffer, suffix="pkl")
        else:
            super().save_replay_buffer(path)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfCheckpointMixin],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfCheckpointMixin:
        """
        SB3's ``load`` after :func:`read_metadata`'s checks; a seeded model gets its saved RNG states back (unless
        ``seed`` is passed), so that ``learn(reset_num_timesteps=False)`` continues the run.

        :param path: the zip or an open binary file
        :param env: the env to continue on (None for prediction only)
        :param device: the device of the networks
        :param custom_objects: objects used instead of the unpickled ones (SB3's meaning)
        :param print_system_info: print the system info of the saving and of this machine
        :param force_reset: reset the env before training (SB3's meaning)
        :param kwargs: attributes to change on the loaded model
        """
        metadata = read_metadata(path, cls)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if metadata is not None and model.seed is not None and "seed" not in kwargs:
            set_rng_state(metadata["rng"], model.action_space)
        return model

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        SB3's ``load_replay_buffer``; a truncated file or a buffer of another class fails with a clear error and
        leaves the current buffer in place.

        :param path: the pickle or an open binary file
        :param truncate_last_traj: SB3's meaning (``HerReplayBuffer`` only)
        """
        previous = self.replay_buffer
        expected = self.replay_buffer_class or ReplayBuffer
        try:
            super().load_replay_buffer(path, truncate_last_traj)
        except (EOFError, pickle.UnpicklingError) as error:
            self.replay_buffer = previous
            raise ValueError(
                f"{path} is not a complete pickled replay buffer ({error}): it is truncated or corrupt (an interrupted "
                "copy, a full disk, or a save by a version without atomic writes). Load an earlier checkpoint's buffer."
            ) from error
        except AssertionError:
            if isinstance(self.replay_buffer, ReplayBuffer):
                raise
            # else SB3's "must inherit from ReplayBuffer": replaced by the error below, which names both classes
        if not isinstance(self.replay_buffer, expected):
            loaded, self.replay_buffer = self.replay_buffer, previous
            raise TypeError(f"{path} holds a {type(loaded).__name__}, but {type(self).__name__} needs a {expected.__name__}.")
        if isinstance(self.replay_buffer, MultiTaskReplayBuffer):
            # Its storage does not depend on n_envs (only add's row count does): resume with any number of envs.
            self.replay_buffer.n_envs = self.n_envs

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_transition_stored"]

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        self._transition_stored = False  # a callback that stopped the last learn() may have left it set
        if isinstance(callback, list):
            callback = CallbackList(callback)
        elif not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        return super()._init_callback([_StoreTransitionFirst(), callback], progress_bar)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        self._last_episode_starts = dones
        if self._transition_stored:  # already stored by _StoreTransitionFirst, before the callbacks
            self._transition_stored = False
            return
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
