"""The study's overlays (configs/study/*.yaml, docs/accuracy.md): each composes with the
default into the default plus exactly the switches it names, so a study row measures what
its name says."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import parsed_fit_config

from grip_lightning.experiments.compare import flatten

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "configs" / "apolloscape_grip_pp.yaml"
OVERLAYS = sorted((ROOT / "configs" / "study").glob("*.yaml"))

#: What the authors' whole recipe must hold: items 2-7 of docs/accuracy.md's switch table.
AUTHORS_RECIPE = {
    "model.loss": "velocity_l1",
    "model.net.init_args.relu_after_graph": True,
    "model.net.init_args.temporal_kernel": 5,
    "model.net.init_args.dropout_at": "decoder",
    "model.net.init_args.input_batchnorm": True,
    "model.net.init_args.heading_input": True,
    "model.net.init_args.graph_init": "ones",
    "data.hops": 2,
    "data.graph_norm": "authors",
}


#: Set from data.* by the CLI's links (and the config list itself): not the overlay's own.
LINKED = {f"model.net.init_args.{k}" for k in ("history", "future", "hops", "max_agents")}


@pytest.fixture(scope="module")
def base(fit_parser) -> dict:
    return parsed_fit_config(fit_parser, BASE)


@pytest.mark.parametrize("overlay", OVERLAYS, ids=[p.stem for p in OVERLAYS])
def test_overlay_is_the_default_plus_its_own_keys(fit_parser, base, overlay):
    got = parsed_fit_config(fit_parser, BASE, overlay)
    own = {k: v for k, v in flatten(yaml.safe_load(overlay.read_text()) or {}).items()}
    assert own.get("run.name") == f"study_{overlay.stem}"
    for key, value in own.items():
        assert got[key] == value, (overlay.stem, key)
    changed = {k for k in got if got[k] != base.get(k)} - {"config"} - LINKED
    assert changed <= set(own), (overlay.stem, changed - set(own))


def test_authors_recipe_is_items_2_to_7(fit_parser):
    got = parsed_fit_config(fit_parser, BASE, ROOT / "configs" / "study" / "authors_recipe.yaml")
    assert {k: got[k] for k in AUTHORS_RECIPE} == AUTHORS_RECIPE
    assert got["data.split_points"] is False  # the schedule is its own overlay


def test_split_points_overlay_matches_the_defaults_steps(fit_parser, base):
    """Epochs of 11 split points at the overlay's batch size ~ as many optimiser steps as
    the default's epochs of one step per batch at its own (steps per epoch ~ 1 / batch)."""
    got = parsed_fit_config(fit_parser, BASE, ROOT / "configs" / "study" / "split_points.yaml")
    assert got["data.split_points"] is True and got["data.split_min_history"] == 1
    steps_per_batch = 12 - got["data.split_min_history"]  # ApolloScape: 12-frame windows
    ratio = (got["trainer.max_epochs"] * steps_per_batch / got["data.batch_size"]) / (
        base["trainer.max_epochs"] / base["data.batch_size"])
    assert 0.95 <= ratio <= 1.05


def test_combined_member_is_its_two_overlays_composed(fit_parser):
    """agent_attention_2_epochs_70.yaml is the fold runs' `--config agent_attention_2.yaml
    --config epochs_70.yaml` in one file (make submit names a member by one overlay)."""
    study = ROOT / "configs" / "study"
    one = parsed_fit_config(fit_parser, BASE, study / "agent_attention_2_epochs_70.yaml")
    two = parsed_fit_config(fit_parser, BASE, study / "agent_attention_2.yaml",
                            study / "epochs_70.yaml")
    differ = {k for k in one.keys() | two.keys() if one.get(k) != two.get(k)}
    assert differ <= {"config", "run.name"}, differ
    assert one["trainer.max_epochs"] == 70
    assert one["model.net.init_args.attention_layers"] == 2
