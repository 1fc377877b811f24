"""Runs trained before the package was split into layers keep loading.

nerfstudio writes a run's ``config.yml`` with PyYAML's full dumper: every config and target class is named by its
module path (``!!python/object:cues3d_ns.model.Cues3DModelConfig``, ``!!python/name:cues3d_ns.pipeline.Cues3DPipeline``).
``fixtures/config_before_layers.yml`` is the config.yml of a cues3d-tiny demo run written before the move; it is
loaded here the way ``nerfstudio.utils.eval_utils.eval_setup`` does (``yaml.load(text, Loader=yaml.Loader)``).
"""

import importlib
from pathlib import Path

import pytest
import yaml

from cues3d_ns.method.datamanager import Cues3DDataManager, Cues3DDataManagerConfig, PerImagePixelSampler
from cues3d_ns.method.model import Cues3DModel, Cues3DModelConfig
from cues3d_ns.method.pipeline import Cues3DPipeline, Cues3DPipelineConfig
from cues3d_ns.method.trainer import Cues3DTrainer, Cues3DTrainerConfig

CONFIG = Path(__file__).parent / "fixtures" / "config_before_layers.yml"


def test_the_fixture_names_the_old_module_paths():
    text = CONFIG.read_text()
    for old in ("cues3d_ns.trainer.Cues3DTrainerConfig", "cues3d_ns.pipeline.Cues3DPipelineConfig",
                "cues3d_ns.datamanager.Cues3DDataManagerConfig", "cues3d_ns.model.Cues3DModelConfig",
                "cues3d_ns.model.Cues3DModel", "cues3d_ns.pipeline.Cues3DPipeline"):
        assert old in text, old


def test_a_config_written_before_the_move_loads_into_the_new_classes():
    config = yaml.load(CONFIG.read_text(), Loader=yaml.Loader)
    assert type(config) is Cues3DTrainerConfig and config._target is Cues3DTrainer
    assert type(config.pipeline) is Cues3DPipelineConfig and config.pipeline._target is Cues3DPipeline
    dm = config.pipeline.datamanager
    assert type(dm) is Cues3DDataManagerConfig and dm._target is Cues3DDataManager
    assert type(config.pipeline.model) is Cues3DModelConfig and config.pipeline.model._target is Cues3DModel
    # the values come through as written
    assert config.method_name == "cues3d-tiny" and config.pipeline.model.num_instances > 0


@pytest.mark.parametrize("old, new", [
    ("config", "method.config"), ("model", "method.model"), ("pipeline", "method.pipeline"),
    ("datamanager", "method.datamanager"), ("trainer", "method.trainer"), ("instance_field", "method.instance_field"),
    ("viewer_controls", "method.viewer_controls"), ("label_store", "method.state"),
    ("semantic_state", "method.state"), ("rng_state", "method.state"), ("losses", "core.losses"),
    ("disambiguation", "core.disambiguation"), ("mask_extraction", "core.mask_extraction"),
    ("palette", "core.palette"), ("clip_features", "core.clip_features"), ("metrics", "core.metrics"),
    ("grouping_metrics", "core.grouping_metrics"), ("extras", "core.extras"), ("label_io", "io.label_io"),
    ("safe_io", "io.safe_io"), ("progress", "io.progress"), ("sens", "data.sens"), ("mask_import", "data.masks"),
    ("synth", "data.synth"), ("input_checks", "data.input_checks"), ("evaluation", "runs.evaluate"),
    ("eval_summary", "runs.eval_summary"), ("batch", "runs.batch"),
])
def test_an_old_module_path_is_the_moved_module(old, new):
    assert importlib.import_module(f"cues3d_ns.{old}") is importlib.import_module(f"cues3d_ns.{new}")


def test_split_modules_still_offer_their_old_names():
    from cues3d_ns import datasets, export, inference, query, semantics, superpoints

    assert datasets.convert_scannet and datasets.read_ply_vertices and datasets.DatasetError
    assert export.write_labelled_points and export.read_ply and export.write_ply
    assert inference.load_pipeline and inference.render_frames and inference.to_model_frame
    assert inference.vote_semantics and inference.vote_with_clip and inference.save_vote_result
    assert query.compute_instance_embeddings and query.rank_with_embeddings
    assert semantics.voting_matrix and semantics.save_votes and semantics.load_votes
    assert superpoints.segment_mesh and superpoints.read_mesh and superpoints.read_superpoints


def test_old_pixel_sampler_names_resolve():
    from cues3d_ns import datamanager

    assert datamanager.PerImagePixelSampler is PerImagePixelSampler


def test_entry_points_name_the_new_modules():
    import tomllib

    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    targets = [project["scripts"]["cues3d"], *project["entry-points"]["nerfstudio.method_configs"].values()]
    for target in targets:
        module, attr = target.split(":")
        assert module.split(".")[1] in ("cli", "method"), target
        assert getattr(importlib.import_module(module), attr) is not None
    # the console script installed before the move (cues3d_ns.cli:entrypoint) keeps working too
    assert importlib.import_module("cues3d_ns.cli").entrypoint is importlib.import_module("cues3d_ns.cli.main").entrypoint
