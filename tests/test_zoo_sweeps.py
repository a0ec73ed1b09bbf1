"""Sweeps: ``python -m sb3_elue.zoo train -optimize`` workers started at the same moment on one new study, on sqlite
(always) and on PostgreSQL (where SB3_ELUE_TEST_POSTGRES_URL names a server: .ci/run starts one), and the launcher's
creation of the study that lets them start together."""

import multiprocessing
import os
import subprocess
import sys
import uuid
from pathlib import Path

import optuna
import pytest
import sqlalchemy
from test_zoo import RUN_NAME, train_args, zoo

from sb3_elue import ELUE
from sb3_elue.zoo import convert_elue_params, create_study

POSTGRES_URL = os.environ.get("SB3_ELUE_TEST_POSTGRES_URL")
FINISHED = {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}
N_AT_ONCE = 4  # processes creating one new study's storage at the same moment (more than 2: the race is near certain)


def run_workers(root: Path, storage: str, name: str, n_trials: int, *args: str) -> list[str]:
    """
    Two optimize workers started at once on one study, ``n_trials`` each; fail with a worker's log.

    :return: each worker's output
    """
    command = train_args("-f", "logs", "-optimize", "--n-trials", str(n_trials), "--storage", storage, "--study-name", name)
    # Each worker its own seed (workers with the same seed would sample the same trials) and log file (a full pipe
    # would stall a worker until the other ends).
    logs = [root / f"worker{seed}.log" for seed in (1, 2)]
    workers = []
    for seed, log in enumerate(logs, start=1):
        with open(log, "w") as file:
            worker = [sys.executable, "-m", "sb3_elue.zoo", *command, *args, "--no-optim-plots", "--seed", str(seed)]
            workers.append(subprocess.Popen(worker, cwd=root, stdout=file, stderr=subprocess.STDOUT))
    for worker, log in zip(workers, logs, strict=True):
        assert worker.wait(timeout=180) == 0, log.read_text()[-3000:]
    return [log.read_text() for log in logs]


@pytest.fixture
def postgres_url() -> str:
    """A new, empty database on the test server (dropped afterwards): the first workers create its schema."""
    if POSTGRES_URL is None:
        pytest.skip("SB3_ELUE_TEST_POSTGRES_URL is unset: .ci/run starts a PostgreSQL server and sets it")
    url = sqlalchemy.make_url(POSTGRES_URL)
    database = f"sb3_elue_{uuid.uuid4().hex[:12]}"

    def execute(statement: str) -> None:
        engine = sqlalchemy.create_engine(url, isolation_level="AUTOCOMMIT")
        with engine.connect() as connection:
            connection.execute(sqlalchemy.text(statement))
        engine.dispose()  # no pooled connection left for forked workers to inherit

    execute(f'CREATE DATABASE "{database}"')
    yield url.set(database=database).render_as_string(hide_password=False)
    execute(f'DROP DATABASE "{database}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", "postgresql"])
def new_storage(request, tmp_path) -> str:
    """The URL of a storage that does not exist yet."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'study.db'}"
    return request.getfixturevalue("postgres_url")


@pytest.fixture(scope="module")
def sqlite_study(tmp_path_factory) -> tuple[Path, str, str, list[str]]:
    """Two optimize workers started at once on a new sqlite study (not created beforehand), 2 trials each."""
    root = tmp_path_factory.mktemp("optimize")
    storage, name = f"sqlite:///{root / 'study.db'}", "point-goal"
    outputs = run_workers(root, storage, name, 2, "--eval-episodes", "2", "--pruner", "none")
    return root, storage, name, outputs


def _create_at_once(storage: str, name: str, barrier, results) -> None:
    barrier.wait()
    try:
        create_study(storage, name)  # the launcher's delay: a shorter one lets the losers race each other again
        results.put("ok")
    except BaseException as error:  # SystemExit included: report whatever ended the worker
        results.put(repr(error))


def test_create_study_survives_workers_starting_at_once(new_storage):
    """Without the retry, some of N processes creating a new storage at once fail (UNIQUE constraint failed:
    alembic_version, table ... already exists: on sqlite, in each of 5 rounds we tried); with it, all join the study."""
    context = multiprocessing.get_context("fork")  # the parent has imported everything: all start within a ms
    barrier, results = context.Barrier(N_AT_ONCE), context.Queue()
    processes = [
        context.Process(target=_create_at_once, args=(new_storage, "at-once", barrier, results)) for _ in range(N_AT_ONCE)
    ]
    for process in processes:
        process.start()
    outcomes = [results.get(timeout=60) for _ in processes]
    for process in processes:
        process.join(timeout=60)
    assert outcomes == ["ok"] * N_AT_ONCE
    assert optuna.study.get_all_study_names(new_storage) == ["at-once"]
    assert optuna.load_study(study_name="at-once", storage=new_storage).direction == optuna.study.StudyDirection.MAXIMIZE


def test_create_study_retries_once(monkeypatch, tmp_path):
    storage, calls = f"sqlite:///{tmp_path / 'study.db'}", []
    real_create_study = optuna.create_study
    lost_race = sqlalchemy.exc.IntegrityError("INSERT INTO alembic_version", {}, Exception("UNIQUE constraint failed"))

    def fails_first(**kwargs):
        calls.append(kwargs)
        if len(calls) == 1:
            raise lost_race
        return real_create_study(**kwargs)

    monkeypatch.setattr(optuna, "create_study", fails_first)
    study = create_study(storage, "s", retry_delay=0.0)
    assert len(calls) == 2 and study.study_name == "s" and study.direction == optuna.study.StudyDirection.MAXIMIZE
    assert calls[1] == {"storage": storage, "study_name": "s", "load_if_exists": True, "direction": "maximize"}

    def always_fails(**kwargs):
        calls.append(kwargs)
        raise sqlalchemy.exc.OperationalError("connect", {}, Exception("could not connect to server"))

    monkeypatch.setattr(optuna, "create_study", always_fails)
    with pytest.raises(SystemExit, match=r"(?s)tried twice.*could not connect.*optuna create-study --storage"):
        create_study(storage, "s", retry_delay=0.0)
    assert len(calls) == 4, "one retry, no more"


def test_sqlite_workers_started_at_once_share_a_new_study(sqlite_study):
    _, storage, name, outputs = sqlite_study
    assert [output.count("finished with value") for output in outputs] == [2, 2]
    trials = optuna.load_study(study_name=name, storage=storage).trials
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    assert all("kl_weight" in t.params and "latent_dim" in t.params for t in trials)


def test_trial_id_retrains_a_stored_trial(sqlite_study):
    root, storage, name, _ = sqlite_study
    zoo(
        *train_args("-f", "retrain", "--storage", storage, "--study-name", name, "--trial-id", "1", "--eval-freq", "-1"),
        cwd=root,
    )
    params = optuna.load_study(study_name=name, storage=storage).trials[1].params
    model = ELUE.load(root / "retrain" / "elue" / f"{RUN_NAME}_1" / f"{RUN_NAME}.zip")
    expected = convert_elue_params(params)
    assert model.kl_weight == params["kl_weight"] and model.max_context == params["max_context"]
    assert model.batch_size == expected["batch_size"] and model.policy.latent_dim == params["latent_dim"]
    assert model.policy.net_arch == expected["policy_kwargs"]["net_arch"]


def test_postgres_workers_share_one_study(postgres_url, tmp_path):
    """The documented cluster sweep, on one machine: workers on a PostgreSQL study, the zoo's default (median)
    pruner, one evaluation per trial."""
    name = "point-goal"
    run_workers(tmp_path, postgres_url, name, 2, "--n-evaluations", "1", "--eval-episodes", "2")
    trials = optuna.load_study(study_name=name, storage=postgres_url).trials
    assert len(trials) == 2 * 2, "every trial asked for, none lost"
    assert {t.state for t in trials} <= FINISHED, [t.state for t in trials]
    assert all(t.state == optuna.trial.TrialState.PRUNED or t.value is not None for t in trials)
