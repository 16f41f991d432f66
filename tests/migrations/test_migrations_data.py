"""Upgrades keep data: a database made at the first migration and filled with realistic
rows is upgraded one revision at a time, and after every step every row of every table
is still there, unchanged in every column it had, with no reference left dangling; each
step then adds rows that use what it added. Downgrades step back the same way, keeping
the rows of every table that survives. SQLite and PostgreSQL.

Every migration needs an entry in STEPS (a test fails without one): the rows that use
what it adds (``seed``), and, when it rewrites existing rows, a ``check`` of that.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from alembic.script import ScriptDirectory
from sqlalchemy import JSON, Boolean, DateTime, Float, Integer, MetaData, String, Table, select
from sqlalchemy.engine import Connection

from app import migrate
from app.backup.rows import all_rows, reflect
from app.db import create_db_engine
from app.jobs.models import inputs_key
from tests.support.databases import fresh_postgres_database

Rows = dict[str, list[dict[str, Any]]]
Ids = dict[str, int]
WHEN = dt.datetime(2026, 3, 14, 9, 26, 53, tzinfo=dt.UTC)


def add(connection: Connection, table_name: str, **values: Any) -> Any:
    """Insert one row, filling the NOT NULL columns not given with plausible values of
    their type; returns its primary key (the first primary-key column)."""
    table = Table(table_name, MetaData(), autoload_with=connection)
    row = dict(values)
    for column in table.columns:
        if column.name in row or column.nullable or column.primary_key:
            continue
        kind = column.type
        if isinstance(kind, JSON):
            row[column.name] = {}
        elif isinstance(kind, Boolean):
            row[column.name] = False
        elif isinstance(kind, DateTime):
            row[column.name] = WHEN
        elif isinstance(kind, Float):
            row[column.name] = 0.25
        elif isinstance(kind, Integer):
            row[column.name] = 0
        elif isinstance(kind, String):
            row[column.name] = f"{column.name} of {table_name}"[: kind.length or 64]
    primary = next(iter(table.primary_key.columns))
    return connection.execute(table.insert().values(row).returning(primary)).scalar_one()


def _seed_core(c: Connection, ids: Ids) -> None:
    """0001: people, a project of tagged photos, reviewed cells and their history."""
    ids["ann"] = add(c, "users", email="ann@example.org", display_name="Ann", is_admin=True)
    ids["bob"] = add(c, "users", email="bob@example.org", password_hash="$argon2id$x")
    ids["project"] = add(
        c,
        "projects",
        name="Moreton Bay 2026",
        classes=[{"name": n, "colour": "#999999"} for n in ("Background", "Ferny", "Strappy")],
        grid_rows=2,
        grid_cols=3,
        prompts={"background": ["a photo of sand"], "seagrass": ["a photo of seagrass"]},
        created_by=ids["ann"],
    )
    add(c, "memberships", project_id=ids["project"], user_id=ids["bob"], role="annotator")
    add(c, "api_tokens", user_id=ids["ann"], token_hash="a" * 64, prefix="sgt_ann")
    add(c, "browser_sessions", user_id=ids["bob"], token_hash="b" * 64)
    add(c, "login_links", user_id=ids["bob"], token_hash="c" * 64, used_at=WHEN)
    for n in range(3):
        image = add(
            c,
            "images",
            project_id=ids["project"],
            sha256=f"{n:064x}",
            original_filename=f"transect-{n}.jpg",
            width=4624,
            height=2600,
            size_bytes=3_000_000 + n,
            mime="image/jpeg",
            site="Amity Point",
            latitude=-27.4 - n / 100,
            longitude=153.4,
            depth=2.5,
            taken_at=WHEN,
            uploaded_by=ids["bob"],
            labels_version=1,
        )
        ids[f"image{n}"] = image
        add(c, "image_labels", image_id=image, label=n % 3, set_by=ids["bob"])
        add(c, "patch_labels", image_id=image, row=0, col=1, label=2, reviewed_by=ids["bob"])
        add(
            c,
            "label_events",
            project_id=ids["project"],
            image_id=image,
            row=0,
            col=1,
            old_label=None,
            new_label=2,
            user_id=ids["bob"],
            labels_version=1,
        )
    _seed_tiny_photo(c, ids)


def _seed_tiny_photo(c: Connection, ids: Ids) -> None:
    """A photo narrower than its project's 2 x 3 grid (0014 marks it too small)."""
    tiny = {"sha256": "1" * 64, "original_filename": "speck.png", "width": 2, "height": 5}
    ids["tiny"] = add(c, "images", project_id=ids["project"], size_bytes=70, **tiny)


def _seed_jobs_models(c: Connection, ids: Ids) -> None:
    """0002: a training job, its model and a fine-tuned child, predictions."""
    job = add(
        c,
        "jobs",
        project_id=ids["project"],
        kind="train_seafeats",
        state="succeeded",
        progress=1.0,
        inputs={"epochs": 10},
        result={"model_version_id": 1},
        created_by=ids["ann"],
    )
    ids["job"] = job
    parent = add(
        c,
        "model_versions",
        project_id=ids["project"],
        kind="seafeats",
        file_key="d" * 64,
        file_sha256="d" * 64,
        file_size=13_000_000,
        classes=["Background", "Ferny", "Strappy"],
        metrics={"f1": 0.93},
        status="active",
        job_id=job,
        created_by=ids["ann"],
    )
    ids["model"] = parent
    add(c, "model_versions", project_id=ids["project"], kind="seafeats", parent_id=parent)
    probs = [[[0.8, 0.1, 0.1]] * 3] * 2
    for n in range(3):
        add(
            c,
            "predictions",
            image_id=ids[f"image{n}"],
            model_version_id=parent,
            rows=2,
            cols=3,
            probs=probs,
            labels=[[0] * 3] * 2,
            uncertainty=0.3,
            margin=0.7,
        )


def _seed_policy(c: Connection, ids: Ids) -> None:
    add(c, "retraining_policies", project_id=ids["project"], mode="auto", kinds=["seafeats"])


def _seed_pseudo_cache(c: Connection, ids: Ids) -> None:
    add(c, "pseudo_label_cache", sha256="0" * 64, fingerprint="e" * 64, cells=[[0, 0, "sand", {}]])


def _seed_heartbeat(c: Connection, ids: Ids) -> None:
    add(c, "worker_heartbeats", worker_id="celery@gpu1#42", queues=["gpu"], pid=42)


def _seed_token_expiry(c: Connection, ids: Ids) -> None:
    add(c, "api_tokens", user_id=ids["bob"], token_hash="f" * 64, prefix="sgt_bob", expires_at=WHEN)


def _check_unclassified_default(c: Connection, ids: Ids) -> None:
    projects = Table("projects", MetaData(), autoload_with=c)
    assert c.execute(select(projects.c.unclassified_cells)).scalars().all() == [False]


def _seed_unclassified(c: Connection, ids: Ids) -> None:
    project = add(
        c, "projects", name="Fish survey", classes=[], prompts={}, unclassified_cells=True
    )
    image = add(c, "images", project_id=project, sha256="9" * 64, width=8, height=8, size_bytes=1)
    add(c, "patch_labels", image_id=image, row=1, col=2, label=-1)


QUEUED_INPUTS = {"model_version_id": 1, "image_ids": [1, 2], "skip_existing": True}


def _seed_folder(c: Connection, ids: Ids) -> None:
    """0008: a photo from a folder tree; and a job still queued when 0009 comes."""
    image = {"sha256": "8" * 64, "folder": "site-a/Ferny", "width": 8, "height": 8, "size_bytes": 1}
    add(c, "images", project_id=ids["project"], **image)
    job = {"kind": "predict", "state": "queued", "inputs": QUEUED_INPUTS}
    ids["queued"] = add(c, "jobs", project_id=ids["project"], **job)


def _check_inputs_key(c: Connection, ids: Ids) -> None:
    """0009 gives the queued job made before it its inputs digest, not finished ones."""
    jobs = Table("jobs", MetaData(), autoload_with=c)
    keys = dict(c.execute(select(jobs.c.id, jobs.c.inputs_key)).all())
    assert keys == {ids["job"]: None, ids["queued"]: inputs_key(QUEUED_INPUTS)}


def _check_account_limits(c: Connection, ids: Ids) -> None:
    """0010: users made before it may not create projects; links made before it sign in."""
    users = Table("users", MetaData(), autoload_with=c)
    assert set(c.execute(select(users.c.may_create_projects)).scalars()) == {False}
    links = Table("login_links", MetaData(), autoload_with=c)
    assert set(c.execute(select(links.c.purpose)).scalars()) <= {"sign_in"}


def _seed_account_limits(c: Connection, ids: Ids) -> None:
    add(c, "users", email="maker@example.org", display_name="maker", may_create_projects=True)


def _seed_webhooks(c: Connection, ids: Ids) -> None:
    """0011: a hook and one delivery in its log."""
    hook = add(
        c,
        "webhooks",
        project_id=ids["project"],
        url="https://lab.example.org/hook",
        events=["training.finished"],
        secret="s" * 32,
        active=True,
    )
    add(c, "webhook_deliveries", webhook_id=hook, event="training.finished", status="sent")


def _seed_point_imports(c: Connection, ids: Ids) -> None:
    """0012: a point import, a remembered code, and a cell it labelled."""
    record = add(c, "point_imports", project_id=ids["project"], filename="points.csv")
    add(c, "point_code_mappings", project_id=ids["project"], code="SG_Strap", label=2)
    image = add(
        c, "images", project_id=ids["project"], sha256="7" * 64, width=8, height=8, size_bytes=1
    )
    add(c, "patch_labels", image_id=image, row=0, col=0, label=2, point_import_id=record)


def _seed_link_project(c: Connection, ids: Ids) -> None:
    """0014: an invitation's sign-in link naming its project."""
    add(c, "login_links", user_id=ids["bob"], token_hash="d" * 64, project_id=ids["project"])


def _check_unmappable(c: Connection, ids: Ids) -> None:
    """0016 marks the photo made before it that is smaller than its grid, and no other."""
    images = Table("images", MetaData(), autoload_with=c)
    marked = c.execute(
        select(images.c.id, images.c.unmappable, images.c.unmappable_reason).where(
            images.c.unmappable.is_not(None)
        )
    ).all()
    assert [(i, kind) for i, kind, _ in marked] == [(ids["tiny"], "too_small")]
    assert marked[0][2].startswith("Too small to map: 2x5 px")


def _seed_unmappable(c: Connection, ids: Ids) -> None:
    """0016: a photo whose stored file a predict job could not read."""
    add(
        c,
        "images",
        project_id=ids["project"],
        sha256="2" * 64,
        width=640,
        height=480,
        size_bytes=1,
        unmappable="unreadable",
        unmappable_reason="Cannot be read: the stored file does not open as a photo (truncated)",
    )


def _seed_surveys(c: Connection, ids: Ids) -> None:
    """0017: a dated survey, a photo on a transect of it, and a project's cover groups."""
    survey = add(c, "surveys", project_id=ids["project"], name="2026-03 visit", date=WHEN.date())
    image = {"sha256": "6" * 64, "width": 8, "height": 8, "size_bytes": 1, "transect": "T1"}
    add(c, "images", project_id=ids["project"], survey_id=survey, **image)
    cover = {"cover_classes": True, "class_groups": {"Seagrass": ["Ferny", "Strappy"]}}
    add(c, "projects", name="Grouped", classes=[], prompts={}, **cover)


def _check_kept_by_hand(c: Connection, ids: Ids) -> None:
    """0018: a project made before it keeps training by hand (the new automatic default
    is for projects made after), and one that chose its policy keeps that choice."""
    policies = Table("retraining_policies", MetaData(), autoload_with=c)
    rows = {r.project_id: r for r in c.execute(select(policies)).all()}
    projects = Table("projects", MetaData(), autoload_with=c)
    assert set(rows) == set(c.execute(select(projects.c.id)).scalars())  # one each now
    assert all(r.min_new_reviewed_images == 5 for r in rows.values())
    assert rows[ids["project"]].mode == "auto"  # chosen in 0003's seed
    assert rows[ids["project"]].kinds == ["seafeats"]
    others = [r for pid, r in rows.items() if pid != ids["project"]]
    assert others and all(r.mode == "manual" for r in others)


def _seed_cover_bounds(c: Connection, ids: Ids) -> None:
    """0019: a project binning cover on a scale of its own."""
    bounds = {"cover_classes": True, "cover_class_bounds": [0, 10, 30, 70, 100]}
    add(c, "projects", name="Own scale", classes=[], prompts={}, **bounds)


def _nothing(c: Connection, ids: Ids) -> None:
    return None


@dataclass(frozen=True)
class Step:
    """What one migration's test needs: rows using what it adds, and its own checks."""

    seed: Callable[[Connection, Ids], None] = _nothing
    # Run right after the upgrade, before ``seed``: what it did to the rows already there.
    check: Callable[[Connection, Ids], None] = _nothing
    # Tables and "table.column"s the upgrade removes on purpose (their rows are not kept).
    drops: frozenset[str] = field(default_factory=frozenset)
    # Tables the upgrade adds rows to on purpose (the rows before it are still kept).
    adds: frozenset[str] = field(default_factory=frozenset)


def _seed_prediction_novelty(c: Connection, ids: Ids) -> None:
    """0015: a prediction that says how unlike the training photos its image is."""
    version = add(c, "model_versions", project_id=ids["project"], kind="seaclip")
    novelty = {"status": "unusual", "flagged": True, "percentile": 100.0}
    add(c, "predictions", image_id=ids["image0"], model_version_id=version, novelty=novelty)


STEPS: dict[str, Step] = {
    "0001_initial": Step(seed=_seed_core),
    "0002_jobs_models": Step(seed=_seed_jobs_models),
    "0003_retraining": Step(seed=_seed_policy),
    "0004_pseudo_label_cache": Step(seed=_seed_pseudo_cache),
    "0005_worker_heartbeats": Step(seed=_seed_heartbeat),
    "0006_account_security": Step(seed=_seed_token_expiry),
    "0007_unclassified_cells": Step(seed=_seed_unclassified, check=_check_unclassified_default),
    "0008_image_folder": Step(seed=_seed_folder),
    "0009_job_inputs_key": Step(check=_check_inputs_key),
    "0010_account_limits": Step(seed=_seed_account_limits, check=_check_account_limits),
    "0011_webhooks": Step(seed=_seed_webhooks),
    "0012_point_imports": Step(seed=_seed_point_imports),
    # The table rebuilds: the generic check that every row survives covers them.
    "0013_ids_never_reused": Step(),
    "0014_login_link_project": Step(seed=_seed_link_project),
    "0015_prediction_novelty": Step(seed=_seed_prediction_novelty),
    "0016_unmappable_images": Step(seed=_seed_unmappable, check=_check_unmappable),
    "0017_surveys": Step(seed=_seed_surveys),
    "0018_retrain_by_itself": Step(
        check=_check_kept_by_hand, adds=frozenset({"retraining_policies"})
    ),
    "0019_cover_class_bounds": Step(seed=_seed_cover_bounds),
}


def revisions() -> list[str]:
    """Every revision, first to head."""
    script = ScriptDirectory.from_config(migrate.alembic_config("sqlite://"))
    return [r.revision for r in reversed(list(script.walk_revisions()))]


def test_every_migration_has_a_step() -> None:
    missing = [r for r in revisions() if r not in STEPS]
    assert not missing, (
        f"migrations {missing} have no entry in STEPS of tests/migrations/test_migrations_data.py: "
        "add a Step with rows that use what the migration adds (seed) and, when it rewrites "
        "existing rows, a check of that"
    )
    assert [r for r in STEPS if r not in revisions()] == [], "STEPS names unknown revisions"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'data.db'}"
        return
    with fresh_postgres_database(request.getfixturevalue("postgres_url"), "migrate_data") as url:
        yield url


def _rows(url: str) -> Rows:
    engine = create_db_engine(url)
    try:
        with engine.connect() as connection:
            return all_rows(connection)
    finally:
        engine.dispose()


def _dangling(url: str) -> list[str]:
    """References to rows that do not exist, as "table.column -> parent" (none expected)."""
    engine = create_db_engine(url)
    found = []
    try:
        with engine.connect() as connection:
            for table in reflect(connection):
                for fk in table.foreign_keys:
                    parent = fk.column
                    child = fk.parent
                    orphans = select(child).where(
                        child.is_not(None), child.not_in(select(parent).scalar_subquery())
                    )
                    if connection.execute(orphans).first() is not None:
                        found.append(f"{table.name}.{child.name} -> {parent.table.name}")
    finally:
        engine.dispose()
    return found


def _assert_kept(
    before: Rows,
    after: Rows,
    drops: frozenset[str],
    step: str,
    adds: frozenset[str] = frozenset(),
) -> None:
    """Every row of ``before`` is in ``after``, equal in every column both have (tables
    in ``adds`` may hold more rows after, following the ones before)."""
    for table, rows in before.items():
        if table in drops:
            continue
        assert table in after, f"{step} lost table {table}"
        now = after[table][: len(rows)] if table in adds else after[table]
        assert len(now) == len(rows), f"{step}: {table} has {len(after[table])} rows"
        kept = [c for c in (rows[0] if rows else {}) if f"{table}.{c}" not in drops]
        for column in kept:
            assert column in now[0], f"{step} lost column {table}.{column}"
        projected = [{c: row[c] for c in kept} for row in now]
        assert projected == [{c: row[c] for c in kept} for row in rows], f"{step}: {table}"


def _connected(url: str, work: Callable[[Connection], None]) -> None:
    engine = create_db_engine(url)
    try:
        with engine.begin() as connection:
            work(connection)
    finally:
        engine.dispose()


def _upgrade_with_data(url: str) -> Ids:
    """Upgrade one revision at a time, checking and seeding at each step."""
    ids: Ids = {}
    for revision in revisions():
        step = STEPS[revision]
        before = _rows(url) if revision != revisions()[0] else {}
        migrate.upgrade(url, revision)
        _assert_kept(before, _rows(url), step.drops, revision, step.adds)
        _connected(url, lambda c, s=step: s.check(c, ids))
        _connected(url, lambda c, s=step: s.seed(c, ids))
        assert _dangling(url) == [], revision
    return ids


def test_upgrades_keep_every_row_step_by_step(empty_database: str) -> None:
    ids = _upgrade_with_data(empty_database)
    rows = _rows(empty_database)
    assert migrate.current_revision(empty_database) == migrate.head_revision()
    assert {t for t, r in rows.items() if not r} == set(), "every table holds seeded rows"
    assert len(rows["images"]) == 9 and ids["model"] in {r["id"] for r in rows["model_versions"]}


def test_downgrades_step_back_keeping_the_rows_of_surviving_tables(empty_database: str) -> None:
    _upgrade_with_data(empty_database)
    chain = revisions()
    for index in range(len(chain) - 1, 0, -1):
        before = _rows(empty_database)
        migrate.downgrade(empty_database, chain[index - 1])
        after = _rows(empty_database)
        dropped = frozenset(before.keys() - after.keys())
        removed = frozenset(
            f"{t}.{c}"
            for t in after
            if before.get(t) and after[t]
            for c in before[t][0].keys() - after[t][0].keys()
        )
        _assert_kept(before, after, dropped | removed, f"downgrade of {chain[index]}")
        assert _dangling(empty_database) == [], chain[index]
    first = _rows(empty_database)
    migrate.upgrade(empty_database)
    _assert_kept(first, _rows(empty_database), frozenset(), "upgrade after downgrade")
