"""safe_io: atomic writes (complete or absent, never half), checked writer results, symlinks replaced not followed,
checkpoints that skip a truncated file, outputs that refuse to land in a scene's inputs."""

import json
import os
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cues3d_ns.io import safe_io
from cues3d_ns.io.label_io import LabelDataError


def _no_temporaries(folder: Path) -> None:
    assert safe_io.leftover_temporaries(folder) == []


def test_write_text_replaces_atomically_and_keeps_permissions(tmp_path):
    path = tmp_path / "summary.json"
    safe_io.write_json(path, {"a": 1})
    assert path.read_text() == '{\n  "a": 1\n}'
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # as open() would create it, not mkstemp's 0600
    os.chmod(path, 0o640)
    safe_io.write_json(path, {"a": 2})
    assert path.read_text() == '{\n  "a": 2\n}' and path.stat().st_mode & 0o777 == 0o640
    _no_temporaries(tmp_path)


def test_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "data.npz"
    safe_io.save_npz(path, x=np.arange(3))
    before = path.read_bytes()

    def crash(tmp):
        tmp.write_bytes(b"half")  # a writer that dies half-way (full disk, exception, ...)
        raise OSError(28, "No space left on device")

    with pytest.raises(safe_io.WriteError, match=r"data\.npz: could not write the npz file .*No space left"):
        safe_io.atomic_write(path, crash, "npz file")
    assert path.read_bytes() == before
    with np.load(path) as z:
        assert z["x"].tolist() == [0, 1, 2]
    _no_temporaries(tmp_path)


def test_imwrite_false_return_raises_naming_the_file(tmp_path, monkeypatch):
    # cv2.imwrite reports a full disk or an unwritable file by returning False, not by raising: never silent here.
    monkeypatch.setattr(cv2, "imwrite", lambda *args, **kwargs: False)
    with pytest.raises(safe_io.WriteError, match=r"mask\.png: could not write the image \(the writer reported failure"):
        safe_io.write_image(tmp_path / "mask.png", np.zeros((4, 4), np.uint16))
    assert not (tmp_path / "mask.png").exists()
    _no_temporaries(tmp_path)


def test_imwrite_exception_is_one_line_naming_the_file(tmp_path):
    with pytest.raises(safe_io.WriteError, match=r"mask\.nosuchformat: could not write the image \(error: .*extension"):
        safe_io.write_image(tmp_path / "mask.nosuchformat", np.zeros((4, 4), np.uint16))
    _no_temporaries(tmp_path)


def test_image_round_trip_16_bit(tmp_path):
    label = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    safe_io.write_image(tmp_path / "a" / "m.png", label)
    assert np.array_equal(cv2.imread(str(tmp_path / "a" / "m.png"), cv2.IMREAD_UNCHANGED), label)


def test_symlink_is_replaced_not_written_through(tmp_path):
    source = tmp_path / "source.png"
    safe_io.write_image(source, np.full((2, 2), 7, np.uint16))
    link = tmp_path / "out" / "frame.png"
    link.parent.mkdir()
    link.symlink_to(source)
    safe_io.write_image(link, np.full((2, 2), 9, np.uint16))
    assert not link.is_symlink()
    assert cv2.imread(str(link), cv2.IMREAD_UNCHANGED).max() == 9
    assert cv2.imread(str(source), cv2.IMREAD_UNCHANGED).max() == 7  # the user's file is untouched


def test_backup_once_keeps_the_original(tmp_path):
    path = tmp_path / "transforms.json"
    path.write_text("original")
    safe_io.replace_user_file(path, "first edit")
    safe_io.replace_user_file(path, "second edit")
    assert path.read_text() == "second edit"
    assert (tmp_path / "transforms.json.bak").read_text() == "original"


def _checkpoint(path: Path, step: int) -> None:
    safe_io.save_torch(path, {"step": step, "pipeline": {"w": torch.full((1000,), float(step))}})


def test_save_torch_puts_its_temporary_outside_the_checkpoint_folder(tmp_path, monkeypatch):
    models = tmp_path / "run" / "nerfstudio_models"
    seen = {}
    real_save = torch.save

    def spy(obj, f, *args, **kwargs):
        seen["tmp"] = Path(f)
        seen["listing"] = os.listdir(models) if models.exists() else []
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", spy)
    _checkpoint(models / "step-000000004.ckpt", 4)
    # nerfstudio parses every name in nerfstudio_models/ as step-N.ckpt: a temporary there would break ns-viewer.
    assert seen["tmp"].parent == tmp_path / "run" and seen["listing"] == []
    assert os.listdir(models) == ["step-000000004.ckpt"]


def test_truncated_checkpoint_is_skipped_with_a_warning_naming_it(tmp_path):
    models = tmp_path / "nerfstudio_models"
    _checkpoint(models / "step-000000004.ckpt", 4)
    _checkpoint(models / "step-000000008.ckpt", 8)
    latest = models / "step-000000008.ckpt"
    data = latest.read_bytes()
    latest.write_bytes(data[: len(data) // 2])  # what a kill during nerfstudio's own (non-atomic) save leaves
    (models / "notes.txt").write_text("not a checkpoint")  # other files are ignored
    warnings = []
    path, state = safe_io.latest_loadable_checkpoint(models, warn=warnings.append)
    assert path.name == "step-000000004.ckpt" and state["step"] == 4
    assert len(warnings) == 1 and str(latest) in warnings[0] and "skipping it" in warnings[0]
    assert not safe_io.checkpoint_is_complete(latest) and safe_io.checkpoint_is_complete(path)
    assert safe_io.latest_complete_checkpoint(models, warn=lambda m: None) == path
    latest.unlink()
    (models / "step-000000004.ckpt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="none of its 1 checkpoints loads"):
        safe_io.latest_loadable_checkpoint(models, warn=lambda m: None)


def test_edit_checkpoint_changes_only_the_given_entries(tmp_path):
    path = tmp_path / "run" / "nerfstudio_models" / "step-000000003.ckpt"
    _checkpoint(path, 3)
    safe_io.edit_checkpoint(path, {"extra": torch.ones(2)})
    state = torch.load(path)
    assert state["step"] == 3 and torch.equal(state["pipeline"]["w"], torch.full((1000,), 3.0))
    assert torch.equal(state["pipeline"]["extra"], torch.ones(2))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(safe_io.WriteError, match=r"step-000000003\.ckpt: checkpoint does not load"):
        safe_io.edit_checkpoint(path, {"extra": torch.zeros(2)})
    assert zipfile.is_zipfile(path) is False and len(path.read_bytes()) == 100  # not "repaired" into something else


def test_outputs_refuse_scene_input_folders(tmp_path):
    scene = tmp_path / "scene"
    (scene / "gt" / "instance").mkdir(parents=True)
    (scene / "transforms.json").write_text("{}")
    with pytest.raises(safe_io.OutputRefused, match=r"inside the scene's gt/ .*--into-scene"):
        safe_io.refuse_scene_inputs(scene / "gt", "--into-scene")
    with pytest.raises(LabelDataError):  # printed as one line by the package's excepthook
        safe_io.refuse_scene_inputs(scene / "gt" / "instance" / "new", "--into-scene")
    safe_io.refuse_scene_inputs(scene / "renders", "--into-scene")  # elsewhere in the scene is fine
    safe_io.refuse_scene_inputs(tmp_path / "gt", "--into-scene")  # a gt/ that is not a scene's
    with pytest.raises(safe_io.OutputRefused, match="outputs never overwrite inputs"):
        safe_io.check_output_not_input(scene / "gt" / "x", [(scene / "gt", "the GT folder")])


# ---------------------------------------------------------------------------------------------------- commands
def _mask_scene(tmp_path):
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    cv2.imwrite(str(scene / "images" / "a.png"), np.zeros((6, 8, 3), np.uint8))
    (scene / "transforms.json").write_text(json.dumps({"w": 8, "h": 6, "frames": [
        {"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}]}))
    return scene


def test_masks_import_refuses_its_own_output_as_source(tmp_path):
    from cues3d_ns.data.masks import MaskImportError, import_masks

    scene = _mask_scene(tmp_path)
    (scene / "instances").mkdir()
    mask = np.zeros((6, 8), np.uint16)
    mask[:3] = 5
    cv2.imwrite(str(scene / "instances" / "a.png"), mask)
    before = (scene / "instances" / "a.png").read_bytes()
    with pytest.raises(MaskImportError, match=r"instances: is the output folder .*instances \(or inside it\)"):
        import_masks("png", scene / "instances", scene, overwrite=True, verbose=False)
    assert (scene / "instances" / "a.png").read_bytes() == before  # not renumbered in place
    assert not (scene / "transforms.json.bak").exists()


def test_masks_import_overwrite_replaces_a_symlink_not_the_linked_source(tmp_path):
    from cues3d_ns.data.masks import import_masks

    scene = _mask_scene(tmp_path)
    src = tmp_path / "segmenter"
    src.mkdir()
    mask = np.zeros((6, 8), np.uint16)
    mask[:, :4] = 7
    cv2.imwrite(str(src / "a.png"), mask)
    before = (src / "a.png").read_bytes()
    (scene / "instances").mkdir()
    (scene / "instances" / "a.png").symlink_to(src / "a.png")  # masks linked into the scene
    original = (scene / "transforms.json").read_text()
    import_masks("png", src, scene, overwrite=True, verbose=False)
    assert (src / "a.png").read_bytes() == before  # the source mask is untouched (cv2.imwrite would follow the link)
    out = scene / "instances" / "a.png"
    assert not out.is_symlink() and cv2.imread(str(out), cv2.IMREAD_UNCHANGED).max() == 1  # renumbered 7 → 1
    assert (scene / "transforms.json.bak").read_text() == original  # the user's transforms.json, kept
    assert json.loads((scene / "transforms.json").read_text())["frames"][0]["instance_file_path"] == "instances/a.png"


def test_render_labels_and_export_refuse_the_scenes_gt_before_loading_anything(tmp_path):
    from cues3d_ns.cli import Export, RenderLabels

    scene = _mask_scene(tmp_path)
    (scene / "gt").mkdir()
    run = tmp_path / "no_such_run" / "config.yml"
    with pytest.raises(safe_io.OutputRefused, match=r"gt: is inside the scene's gt/ .*--into-scene"):
        RenderLabels(load_config=run, output=scene / "gt").main()
    with pytest.raises(safe_io.OutputRefused, match=r"points\.ply: is inside the scene's gt/"):
        Export(load_config=run, output=scene / "gt" / "points.ply").main()
    with pytest.raises(FileNotFoundError):  # asked for: the check lets it through (and the missing run stops it)
        RenderLabels(load_config=run, output=scene / "gt", into_scene=True).main()
