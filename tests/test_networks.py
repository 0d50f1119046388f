"""The two ObjectMatch networks: preprocessing, Detectron2 behaviours, the released checkpoints' key
maps (built from the expected key/shape lists in tests/fixtures/checkpoints, random values), omslam's
own checkpoints, training, inference and the run integration.

No released weights exist on this machine, so checkpoints here have the released files' exact
names and shapes with made-up values; that proves complete, correctly-placed loading, not accuracy.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import made_once
from typer.testing import CliRunner

from omslam.cli import app
from omslam.errors import CacheWarning, OmslamError
from omslam.objects import checkpoints as ck
from omslam.objects.idnet import IDNet, IDNetConfig, crop_window, crops
from omslam.objects.nocnet import NOC_PRESETS, LevelROIAlign, NOCNet, UnroundedAnchors
from omslam.objects.preprocess import colour_depth, colour_normals, noc_inputs, pad_batch, pixel_grid

FIXTURES = Path(__file__).parent / "fixtures" / "checkpoints"
runner = CliRunner()


def tsv(name: str) -> list[tuple[str, list[int]]]:
    rows = []
    for line in (FIXTURES / name).read_text().splitlines():
        if line.strip():
            key, shape = line.split("\t")
            rows.append((key, [int(x) for x in shape.split("x")] if shape else []))
    return rows


def recognizable(rows) -> dict[str, torch.Tensor]:
    """Tensor number k holds the value k + 1 everywhere, except classifier-like tensors whose row r
    holds 1000 (k + 1) + r, so reordered rows can be told apart. A constant tensor is one value
    broadcast to its shape (stride 0), which ``torch.save`` stores as that one value. Written out,
    the release's NOC file is 570 MB of float32 and the suite wrote 1.6 GB of such files (writing,
    syncing, reading and deleting 240 MB takes 0.9 s here). Loading copies each value into the
    network's own contiguous tensor, as it copies a real file's."""
    out = {}
    for k, (key, shape) in enumerate(rows):
        t = torch.full([1] * len(shape), float(k + 1)).expand(shape)
        if len(shape) >= 1 and any(s in key for s in ("cls_score", "bbox_pred", "mask_head.predictor")):
            t = t * 1000 + torch.arange(shape[0], dtype=torch.float32).view(-1, *[1] * (len(shape) - 1))
        out[key] = t
    return out


# ------------------------------------------------------------------------------------------ preprocessing


def test_depth_colouring_is_matplotlib_jet_r():
    from matplotlib import colormaps

    d = np.array([[0.0, 2.5, 5.0, 10.0]])
    got = colour_depth(d, 10.0)
    want = np.round(colormaps["jet_r"](d / 10.0)[..., :3] * 255).astype(np.uint8)
    assert np.array_equal(got, want)
    assert tuple(got[0, 0]) == (128, 0, 0)  # jet_r(0) is dark red


def test_normals_of_a_fronto_parallel_plane_and_a_slope():
    flat = np.full((48, 64), 2.0, np.float32)
    n = colour_normals(flat)
    assert n.shape == (24, 32, 3)
    assert np.all(n[4:-4, 4:-4] == (255, 128, 128))  # BGR of (0, 0, 1) -> (128, 128, 255) RGB
    slope = np.tile(np.linspace(1.0, 3.0, 64, dtype=np.float32), (48, 1))  # depth grows with u
    s = colour_normals(slope)[12, 16].astype(int)
    assert s[2] < 128 and s[1] == 128  # R (x) < 128: n_x = -dz/du < 0; G (y) untouched


def test_inputs_are_padded_to_multiples_of_32_with_the_mean_colour():
    x = noc_inputs(np.zeros((480, 640, 3), np.uint8), np.ones((480, 640), np.float32))
    assert x["color"].shape == (3, 480, 640) and x["normal"].shape == (3, 240, 320)
    assert torch.allclose(x["color"][:, 0, 0], -torch.tensor([103.530, 116.280, 123.675]))
    assert pad_batch([x["normal"]]).shape == (1, 3, 256, 320)
    # BGR order: a pure red RGB pixel is the last channel
    red = noc_inputs(np.full((32, 32, 3), (255, 0, 0), np.uint8), np.ones((32, 32), np.float32))["color"]
    assert red[2, 0, 0] == pytest.approx(255 - 123.675)


# ------------------------------------------------------------------------------ Detectron2 behaviours


@pytest.fixture(scope="session")
def release_net():
    """The release's network as built, on PyTorch's meta device: its layers without their values
    (the random initialization of its three ResNet-50s was 1.5 s)."""
    with torch.device("meta"):
        return NOCNet()


def test_backbones_follow_detectron2(release_net):
    body = release_net.backbone.body
    for layer in (body.layer2, body.layer3, body.layer4):
        assert layer[0].conv1.stride == (2, 2) and layer[0].conv2.stride == (1, 1)  # STRIDE_IN_1X1
    from torchvision.ops import FrozenBatchNorm2d

    assert isinstance(body.bn1, FrozenBatchNorm2d) and body.bn1.eps == 1e-5
    assert hasattr(release_net, "depth_backbone") and hasattr(release_net, "normal_backbone")


def test_anchors_are_not_rounded():
    a = UnroundedAnchors(((32,),), ((0.5, 1.0, 2.0),)).generate_anchors([32], [0.5, 1.0, 2.0])
    w = a[:, 2] - a[:, 0]
    assert w[0] == pytest.approx(32 / np.sqrt(0.5), abs=1e-4)  # 45.25; torchvision rounds to 46


def test_roi_align_is_aligned_with_detectron2_levels():
    ramp = torch.arange(64, dtype=torch.float32).view(1, 1, 1, 64).expand(1, 1, 64, 64).contiguous()
    feats = {k: ramp for k in ("0", "1", "2", "3")}
    pool = LevelROIAlign(4)
    out = pool(feats, [torch.tensor([[0.0, 0.0, 16.0, 16.0]])])
    # level p2 (stride 4); aligned: cell centre x in feature coordinates is x / 4 - 0.5
    want = (np.arange(4) + 0.5) * 16 / 4 / 4 - 0.5
    assert np.allclose(out[0, 0, 0].numpy(), np.maximum(want, 0), atol=1e-5)
    big = pool({**feats, "3": ramp * 0 + 7}, [torch.tensor([[0.0, 0.0, 600.0, 600.0]])])
    assert torch.all(big == 7)  # sqrt(area) 600 -> level 5 (p5)


def test_pixel_grid_are_cell_centres():
    g = pixel_grid(torch.tensor([[10.0, 20.0, 42.0, 36.0]]), 32)
    assert g.shape == (1, 2, 32, 32)
    assert g[0, 0, 0, 0] == pytest.approx(10.5) and g[0, 1, 0, 0] == pytest.approx(20.25)
    assert g[0, 0, 5, 31] == pytest.approx(41.5)


# ------------------------------------------------------------------------------------- released files


@pytest.mark.heavy
def test_release_noc_checkpoint_loads_completely_and_every_tensor_lands_where_it_should(tmp_path):
    rows = tsv("nocpred_model_sym.tsv")
    assert len(rows) == 904
    d2 = recognizable(rows)
    path = tmp_path / "model_sym.pth"
    torch.save({"model": d2, "iteration": 120000}, path)
    model, rep = ck.load_noc(path)
    assert rep.complete and rep.loaded == len(model.state_dict())
    own = model.state_dict()
    index = {k: i for i, (k, _) in enumerate(rows)}
    renamed = {  # explicit expectations, beyond "every tensor found a same-shaped home"
        "backbone.bottom_up.stem.conv1.weight": "backbone.body.conv1.weight",
        "backbone.bottom_up.stem.conv1.norm.running_var": "backbone.body.bn1.running_var",
        "backbone.bottom_up.res2.0.shortcut.weight": "backbone.body.layer1.0.downsample.0.weight",
        "backbone.bottom_up.res3.0.conv2.norm.bias": "backbone.body.layer2.0.bn2.bias",
        "depth_backbone.bottom_up.res5.2.conv3.weight": "depth_backbone.body.layer4.2.conv3.weight",
        "normal_backbone.fpn_lateral4.weight": "normal_backbone.fpn.inner_blocks.2.0.weight",
        "backbone.fpn_output2.bias": "backbone.fpn.layer_blocks.0.0.bias",
        "proposal_generator.rpn_head.objectness_logits.weight": "rpn.head.cls_logits.weight",
        "proposal_generator.rpn_head.anchor_deltas.bias": "rpn.head.bbox_pred.bias",
        "roi_heads.box_head.fc1.weight": "roi_heads.box_head.fc6.weight",
        "roi_heads.mask_head.mask_fcn3.weight": "roi_heads.mask_head.2.0.weight",
        "roi_heads.mask_head.deconv.weight": "roi_heads.mask_predictor.conv5_mask.weight",
        "roi_heads.noc_head.upsample.0.weight": "roi_heads.noc_head.upsample.0.weight",
        "roi_heads.noc_head.scale_head.2.weight": "roi_heads.noc_head.scale_head.2.weight",
        "roi_heads.noc_head.sym_loss.weight": "roi_heads.noc_head.sym_loss.weight",
    }
    for src, dst in renamed.items():
        assert torch.all(own[dst] == index[src] + 1), (src, dst)
    # every plainly renamed tensor carries its own number
    for key, _ in rows:
        name = ck.detectron2_name(key)
        if name is not None:
            assert torch.all(own[name] == index[key] + 1), key
    # classifier: Detectron2 [c0..c8, bg] -> [bg, c0..c8]
    cls = own["roi_heads.box_predictor.cls_score.weight"][:, 0]
    base = 1000 * (index["roi_heads.box_predictor.cls_score.weight"] + 1)
    assert cls.tolist() == [base + 9] + [base + r for r in range(9)]
    # class-specific box deltas and masks: a zero background row block first
    box = own["roi_heads.box_predictor.bbox_pred.weight"][:, 0]
    base = 1000 * (index["roi_heads.box_predictor.bbox_pred.weight"] + 1)
    assert box[:4].tolist() == [0] * 4 and box[4:].tolist() == [base + r for r in range(36)]
    mask = own["roi_heads.mask_predictor.mask_fcn_logits.bias"]
    base = 1000 * (index["roi_heads.mask_head.predictor.bias"] + 1)
    assert mask[0] == 0 and mask[1:].tolist() == [base + r for r in range(9)]
    assert sorted(rep.filled) == sorted(
        [
            "roi_heads.box_predictor.bbox_pred.weight",
            "roi_heads.box_predictor.bbox_pred.bias",
            "roi_heads.mask_predictor.mask_fcn_logits.weight",
            "roi_heads.mask_predictor.mask_fcn_logits.bias",
        ]
    )


@pytest.mark.heavy
def test_incomplete_checkpoints_fail_unless_partial(tmp_path, monkeypatch):
    rows = [r for r in tsv("nocpred_model_sym.tsv") if not r[0].startswith(("depth_backbone", "normal_backbone"))]
    d2 = recognizable(rows)
    del d2["roi_heads.noc_head.output.bias"]  # missing
    d2["roi_heads.noc_head.extra.weight"] = torch.zeros(3)  # unexpected
    d2["roi_heads.box_head.fc2.weight"] = torch.zeros(512, 1024)  # mis-shaped
    path = tmp_path / "broken.pth"
    torch.save({"model": d2}, path)
    # Only a partial load initializes the network (about 0.8 s for this one): the refused load and the
    # report of `checkpoints check` do not build it again to throw it away.
    initialized = []
    real_init = torch.nn.init.kaiming_uniform_
    monkeypatch.setattr(
        torch.nn.init, "kaiming_uniform_", lambda *a, **kw: initialized.append(1) or real_init(*a, **kw)
    )
    with pytest.raises(OmslamError) as e:
        ck.load_noc(path)
    assert "1 missing, 1 unexpected, 1 mis-shaped" in str(e.value)
    res = runner.invoke(app, ["checkpoints", "check", str(path)])
    assert res.exit_code == 1 and "does not load completely" in res.output and "mis-shaped" in res.output
    assert initialized == []
    torch.manual_seed(5)
    model, rep = ck.load_noc(path, partial=True)
    assert initialized
    assert model.conf.modalities == ("color",)  # branches follow the file's keys
    assert rep.missing == ["roi_heads.noc_head.output.bias"]
    assert rep.unexpected == ["roi_heads.noc_head.extra.weight"]
    assert rep.mismatched == [("roi_heads.box_head.fc7.weight", (1024, 1024), (512, 1024))]
    # What the file lacks keeps the network's own initialization, as a network built from scratch
    # has it (a complete file's load skips the initialization, which it overwrites anyway).
    torch.manual_seed(5)
    fresh = NOCNet(model.conf).state_dict()
    for key in ("roi_heads.noc_head.output.bias", "roi_heads.box_head.fc7.weight"):
        assert torch.equal(model.state_dict()[key], fresh[key]), key


@pytest.mark.parametrize(
    "name,background,count", [("objectid_all_5.tsv", True, 404), ("objectid_no_background.tsv", False, 204)]
)
def test_release_objectid_checkpoints_load_completely(tmp_path, name, background, count):
    rows = tsv(name)
    assert len(rows) == count
    state = recognizable(rows)
    folder = tmp_path / "all_5"
    folder.mkdir()
    torch.save({"model": state, "epoch": 5}, folder / "last_model.pth")
    cfg = {
        "MODEL": {"DEPTH": 18, "EMBED_DIM": 1024, "FREEZE_BN": True, "GLOBAL_POOL_TYPE": "Max"},
        "INPUT": {"DEPTH": True, "NORMAL": False, "BG_INPUT": background},
        "DATA": {"BOX_SCALE": 4.0},
    }
    (folder / "config.yaml").write_text(json.dumps(cfg))
    model, rep = ck.load_id(folder)
    assert rep.complete and model.conf.background is background and model.conf.box_scale == 4.0
    own = model.state_dict()
    index = {k: i for i, (k, _) in enumerate(rows)}
    for key, _ in rows:
        assert torch.all(own[key] == index[key] + 1), key
    assert hasattr(model, "bg_net") is background
    emb = model(torch.rand(2, 3, 224, 224), torch.rand(2, 3, 224, 224), torch.rand(2, 1, 224, 224) > 0.5)
    assert emb.shape == (2, 1024)
    # the folder's config must agree with the file: a background config with the no-background file fails
    if not background:
        (folder / "config.yaml").write_text(json.dumps({**cfg, "INPUT": {**cfg["INPUT"], "BG_INPUT": True}}))
        with pytest.raises(OmslamError, match="missing"):
            ck.load_id(folder)


def test_release_config_options_omslam_cannot_honour_are_refused(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    torch.save({"model": recognizable(tsv("objectid_all_5.tsv"))}, folder / "last_model.pth")
    (folder / "config.yaml").write_text("INPUT: {NORMAL: true}\n")
    with pytest.raises(OmslamError, match="INPUT.NORMAL"):
        ck.load_id(folder)


class NotATensor:  # unpickling this needs code: weights_only refuses it
    def __init__(self):
        self.x = 1


def test_checkpoints_needing_code_are_refused_unless_trusted(tmp_path):
    path = tmp_path / "evil.pth"
    state = {k: v for k, v in recognizable(tsv("objectid_no_background.tsv")).items()}
    torch.save({"model": state, "extra": NotATensor()}, path, pickle_module=pickle)
    with pytest.raises(OmslamError, match="arbitrary code"):
        ck.load_id(path)
    model, rep = ck.load_id(path, trust=True)
    assert rep.complete and not model.conf.background
    res = runner.invoke(app, ["checkpoints", "check", str(path)])
    assert res.exit_code == 2 and "--trust-checkpoint" in res.output
    assert runner.invoke(app, ["checkpoints", "check", str(path), "--trust-checkpoint"]).exit_code == 0


def test_resume_from_a_foreign_last_pth_names_the_file_not_a_flag_train_lacks(tiny_synth, tmp_path):
    out = tmp_path / "noc"
    out.mkdir()
    torch.save({"model": {}, "extra": NotATensor()}, out / "last.pth", pickle_module=pickle)
    res = runner.invoke(app, ["train", "noc", str(tiny_synth), "--out", str(out), "--resume", "--iterations", "2"])
    assert res.exit_code == 2 and "last.pth: was not written by omslam train" in res.output, res.output
    assert "--trust-checkpoint" not in res.output and "Traceback" not in res.output


def test_bad_checkpoint_files_give_one_line_errors(tmp_path):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    noise = tmp_path / "noise.pth"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    for bad in (junk, noise, empty):
        # Corrupt bytes are not "a checkpoint that needs code": no --trust-checkpoint advice.
        res = runner.invoke(app, ["checkpoints", "check", str(bad)])
        assert res.exit_code == 2 and "not a readable torch checkpoint" in res.output, res.output
        assert "arbitrary code" not in res.output and "trust" not in res.output
    for argv in (["checkpoints", "check", str(junk)], ["checkpoints", "check", str(tmp_path / "nope.pth")]):
        res = runner.invoke(app, argv)
        assert res.exit_code == 2 and "Traceback" not in res.output
    assert "omslam train" in runner.invoke(app, ["checkpoints", "check", str(tmp_path / "nope.pth")]).output


# ---------------------------------------------------------------------------------- omslam checkpoints


def small_noc_conf(**kw):
    return dataclasses.replace(NOC_PRESETS["cpu_small"], **kw)


@pytest.mark.heavy
def test_own_checkpoint_round_trip(tmp_path):
    # The colour branches alone: the tests of runs with network objects load every branch's own
    # checkpoint (``tiny_weights``), and here the networks' outputs are compared, at 176 MB of files
    # instead of 373.
    torch.manual_seed(0)
    net = NOCNet(small_noc_conf(score_threshold=0.0, modalities=("color",))).eval()
    ck.save(tmp_path / "m.pth", "noc", net.conf.to_dict(), net, step=7)
    raw = torch.load(tmp_path / "m.pth", weights_only=True)
    assert raw["format"] == "omslam-checkpoint" and raw["kind"] == "noc" and raw["step"] == 7
    back, rep = ck.load_noc(tmp_path / "m.pth")
    assert rep.complete and back.conf == net.conf
    x = noc_inputs(
        np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8), np.full((96, 128), 2.0, np.float32)
    )
    with torch.no_grad():
        a, b = net([x])[0], back([x])[0]
    assert len(a["boxes"]) > 0 and torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["noc"], b["noc"])
    idn = IDNet(IDNetConfig(norm="batch", crop_size=112, background=False))
    ck.save(tmp_path / "i.pth", "objectid", idn.conf.to_dict(), idn)
    back_id, rep = ck.load_id(tmp_path / "i.pth")
    assert rep.complete and back_id.conf == idn.conf
    with pytest.raises(OmslamError, match="not a NOC network"):
        ck.load_noc(tmp_path / "i.pth")


def test_crops_use_the_context_factor_clamped_to_the_image():
    assert crop_window((100, 100, 120, 140), 640, 480, 5.0) == (60, 20, 160, 220)
    assert crop_window((0, 0, 200, 100), 640, 480, 5.0) == (0, 0, 600, 300)
    conf = IDNetConfig(crop_size=32)
    color = np.zeros((48, 64, 3), np.uint8)
    depth = np.tile(np.linspace(1, 4, 64, dtype=np.float32), (48, 1))
    mask = np.zeros((48, 64), bool)
    mask[10:20, 10:30] = True
    rgb, dep, m = crops(conf, color, depth, np.array([[10, 10, 30, 20]]), mask[None])
    assert rgb.shape == dep.shape == (1, 3, 32, 32) and m.shape == (1, 1, 32, 32)
    assert 0 < m.float().mean() < 1
    # depth coloured by the frame's maximum: the far right of the frame (4 m = max) is jet_r(1), dark blue
    assert dep[0, 2, 16, -1] > dep[0, 0, 16, -1]


# ------------------------------------------------------------------------------------------- losses


def test_symmetric_noc_loss_forgives_the_symmetry():
    from omslam.objects.losses import rotation_y, symmetric_noc_l1

    gt = torch.rand(1, 3, 8, 8) - 0.5
    r = rotation_y(np.pi)
    flipped = torch.einsum("ij,bjhw->bihw", r, gt)
    valid = torch.ones(1, 8, 8, dtype=torch.bool)
    assert symmetric_noc_l1(flipped, gt, valid, torch.tensor([1])) < 1e-5  # 2-fold
    assert symmetric_noc_l1(flipped, gt, valid, torch.tensor([0])) > 0.1  # none


def test_procrustes_loss_is_zero_for_true_nocs():
    from omslam.objects.losses import procrustes_losses, rotation_y

    noc = torch.rand(1, 3, 8, 8) - 0.5
    scale = torch.tensor([0.8, 1.2, 0.5])
    pose = torch.eye(4)
    pose[:3, :3] = rotation_y(0.7)
    pose[:3, 3] = torch.tensor([0.2, -0.1, 2.5])
    pts = torch.einsum("ij,jhw->ihw", pose[:3, :3], noc[0] * scale[:, None, None]) + pose[:3, 3, None, None]
    t = {
        "valid": torch.ones(1, 8, 8, dtype=torch.bool),
        "points": pts[None],
        "scales": scale[None],
        "poses": pose[None],
        "symmetry": torch.tensor([0]),
    }
    rot, trans = procrustes_losses(noc, t)
    assert rot < 1e-4 and trans < 1e-6
    rot, _ = procrustes_losses(noc + 0.2 * torch.randn_like(noc), t)
    assert rot > 1e-3


def test_average_precision():
    from omslam.objects.evaluate import average_precision

    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 2) == pytest.approx(0.25)
    assert average_precision(np.array([]), np.array([], bool), 3) == 0.0


# ------------------------------------------------------------------------------ training and inference


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    from omslam.synth.generate import SynthConfig, generate

    conf = SynthConfig(scene_seed=3, frames=6, fps=2.0, width=160, height=120)
    return made_once(tmp_path_factory, "tiny_synth", lambda d: generate(conf, d / "room")) / "room"


@pytest.mark.heavy
def test_training_lowers_the_loss_checkpoints_and_resumes(tiny_synth, tmp_path, monkeypatch):
    from omslam.objects.dataset import open_dataset
    from omslam.objects.training import TrainConfig, train

    ds = open_dataset([tiny_synth])
    # 32 sampled regions per image instead of the preset's 128, and the colour branch alone (training
    # with depth and normals runs in test_cli_train_noc_runs): the same training loop at a sixth of
    # the cost, checkpoints a third the size (this test checks the loop, the losses and resuming).
    conf = TrainConfig(
        iterations=8,
        batch=2,
        lr=1e-3,
        warmup=3,
        save_every=100,  # only the final checkpoint: each save writes 243 MB (model.pth 61, last.pth 182)
        val_every=1000,
        seed=1,
        network_overrides={"roi_batch_per_image": 32, "modalities": ("color",)},
    )
    read = []
    real_read = ck.read
    monkeypatch.setattr(ck, "read", lambda path, *a, **kw: read.append(path) or real_read(path, *a, **kw))
    res = train(conf, ds, tmp_path / "noc")
    assert read == []  # what it saved is not read back (a release-sized last.pth is 600 MB)
    losses = [h["loss"] for h in res["history"] if "loss" in h]
    assert np.mean(losses[-4:]) < 0.7 * np.mean(losses[:4])  # measured: 0.62 (0.53 after 12 steps)
    for f in ("model.pth", "last.pth", "train.json", "loss.png", "train_config.yaml"):
        assert (tmp_path / "noc" / f).is_file()
    # resume: a run stopped after 2 steps (inside the warm-up, with Adam's moments saved) and
    # continued to 4 gives the same history as the first 4 steps of the uninterrupted run (every
    # step is seeded by (seed, step))
    half = train(dataclasses.replace(conf, iterations=2), ds, tmp_path / "noc2")
    assert [h["loss"] for h in half["history"]] == losses[:2]
    cont = train(dataclasses.replace(conf, iterations=4), ds, tmp_path / "noc2", resume=True)
    assert cont["step"] == 4
    # resuming a finished training trains nothing and leaves its checkpoint as it was
    written = (tmp_path / "noc2" / "last.pth").stat().st_mtime_ns
    assert train(dataclasses.replace(conf, iterations=4), ds, tmp_path / "noc2", resume=True)["step"] == 4
    assert (tmp_path / "noc2" / "last.pth").stat().st_mtime_ns == written
    assert np.allclose([h["loss"] for h in cont["history"] if "loss" in h], losses[:4], rtol=1e-4)


@pytest.mark.heavy
def test_objectid_training_lowers_the_triplet_loss(tiny_synth, tmp_path):
    from omslam.objects.dataset import open_dataset
    from omslam.objects.training import TrainConfig, train

    ds = open_dataset([tiny_synth])
    # Without the background branches (the release's all_5 has them; their loading is tested
    # above): the colour and depth branches train as in the preset, at half the cost. Two frames a
    # step at half the preset's rate: the loss falls at every step but one (measured: 18.0 to 10.7
    # in 8 steps); three frames at 1e-3 took 1.7 times as long and their loss went up and down.
    conf = TrainConfig(
        network="objectid",
        iterations=8,
        batch=2,
        lr=5e-4,
        warmup=2,
        save_every=100,
        val_every=8,
        min_gap=2,
        seed=0,
        network_overrides={"background": False},
    )
    res = train(conf, ds, tmp_path / "id", val=ds)
    losses = [h["loss"] for h in res["history"] if "loss" in h]
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])  # measured: 0.65
    assert any("validation" in h for h in res["history"])
    model, rep = ck.load_id(tmp_path / "id" / "model.pth")
    assert rep.complete


def untrained_weights(tmp_path_factory, name: str, every_branch: bool) -> tuple[Path, Path]:
    """An untrained small NOC net with a zero score threshold (so it detects something) and an
    untrained identification net, saved once per run as ``name``: enough to exercise inference,
    caching and the run. Without ``every_branch``, the NOC net has its colour backbone alone and the
    identification net no background branches: 61 and 115 MB against 152 and 221 MB, loaded 0.45 s
    sooner by every command (measured)."""

    def make(d):
        torch.manual_seed(0)
        modalities = {} if every_branch else {"modalities": ("color",)}
        noc = NOCNet(small_noc_conf(score_threshold=0.0, detections_per_image=5, input_scale=1.0, **modalities))
        ck.save(d / "noc.pth", "noc", noc.conf.to_dict(), noc)
        idn = IDNet(IDNetConfig(norm="batch", crop_size=112, background=every_branch))
        ck.save(d / "id.pth", "objectid", idn.conf.to_dict(), idn)

    d = made_once(tmp_path_factory, name, make)
    return d / "noc.pth", d / "id.pth"


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory):
    """Every branch the release has: for the tests of runs and pairs with network objects."""
    return untrained_weights(tmp_path_factory, "tiny_weights", every_branch=True)


@pytest.fixture(scope="session")
def colour_weights(tmp_path_factory):
    """For the tests of the ``objects`` command's cache, its options and its weight folders, which
    need no depth, normal or background branch."""
    return untrained_weights(tmp_path_factory, "colour_weights", every_branch=False)


@pytest.mark.heavy
def test_objects_command_caches_and_visualizes(tiny_synth, colour_weights, tmp_path, monkeypatch):
    from omslam.objects.network import NetworkObjects

    noc, idw = colour_weights
    argv = [
        "objects",
        str(tiny_synth),
        "--out",
        str(tmp_path / "r"),
        "--noc-weights",
        str(noc),
        "--id-weights",
        str(idw),
        "--vis",
        "--max-frames",
        "3",
        "--batch",
        "2",
    ]
    res = runner.invoke(app, argv)
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "r" / "objects" / "summary.json").read_text())
    assert len(summary["frames"]) == 3 and summary["detections"] > 0
    assert len(list((tmp_path / "r" / "objects" / "vis").glob("*.png"))) == 3
    # a rerun reads the cache and never runs the networks
    real_predict = NetworkObjects.predict
    monkeypatch.setattr(NetworkObjects, "predict", lambda self, frames: (_ for _ in ()).throw(AssertionError))
    assert runner.invoke(app, argv).exit_code == 0
    # an entry a machine crash emptied (entries are not flushed to disk) is predicted again, with a warning
    entries = sorted((tmp_path / "r" / "objects").rglob("*.npz"))
    assert len(entries) == 3
    entries[0].write_bytes(b"")
    predicted = []
    monkeypatch.setattr(
        NetworkObjects, "predict", lambda self, frames: predicted.extend(frames) or real_predict(self, frames)
    )
    with pytest.warns(CacheWarning, match="cache entry does not load; predicted again") as caught:
        assert runner.invoke(app, argv).exit_code == 0
    assert len([w for w in caught if issubclass(w.category, CacheWarning)]) == 1  # said once
    assert len(predicted) == 1 and entries[0].stat().st_size > 0
    monkeypatch.setattr(NetworkObjects, "predict", lambda self, frames: (_ for _ in ()).throw(AssertionError))
    # other data into the same folder (a copy elsewhere: the same frame names) runs the networks
    # (the predict above raises); the cache was keyed by frame name alone and gave it the first's
    other = tmp_path / "elsewhere"
    shutil.copytree(tiny_synth, other)
    assert isinstance(runner.invoke(app, [argv[0], str(other), *argv[2:]]).exception, AssertionError)
    # what the command's help shows next: a run into the same folder, from those predictions (it was
    # refused: "not an omslam run folder (it holds 'objects')")
    weights = ["--noc-weights", str(noc), "--id-weights", str(idw)]
    res = runner.invoke(
        app,
        ["run", str(tiny_synth), "--out", str(tmp_path / "r"), "--objects", "network", *weights]
        + ["--stride", "1", "--max-frames", "3", "--matcher", "sift", "--no-mesh"],
    )
    assert res.exit_code == 0, res.output
    from omslam.data.open import open_sequence

    seq = open_sequence(tiny_synth)
    net = NetworkObjects(noc, idw, tmp_path / "r" / "objects", data=seq)
    obs = net(seq[0], seq.records[0].name)
    assert obs and obs[0].embedding.shape == (1024,) and obs[0].grid_uv.shape == (1024, 2)


def test_predictions_of_a_capture_rewritten_in_place_are_made_again(tiny_synth, colour_weights, tmp_path, monkeypatch):
    """The predictions are named by frame: a capture exported again into its folder was given the
    earlier images' objects."""
    from omslam.objects.network import NetworkObjects

    data = tmp_path / "room"
    shutil.copytree(tiny_synth, data)
    noc, idw = colour_weights
    argv = ["objects", str(data), "--out", str(tmp_path / "r"), "--noc-weights", str(noc), "--id-weights", str(idw)]
    assert runner.invoke(app, [*argv, "--max-frames", "2"]).exit_code == 0
    images = sorted((data / "rgb").glob("*.png"))
    for path, content in zip(images, [p.read_bytes() for p in images][::-1]):
        path.write_bytes(content)
    monkeypatch.setattr(NetworkObjects, "predict", lambda self, frames: (_ for _ in ()).throw(AssertionError))
    with pytest.warns(CacheWarning, match="changed on disk since it was cached; emptied"):
        res = runner.invoke(app, [*argv, "--max-frames", "2"])
    assert isinstance(res.exception, AssertionError)  # predicted again, not read from the cache


@pytest.mark.heavy
def test_objects_command_reads_a_colour_and_depth_folder_with_its_depth_unit(colour_weights, tmp_path, monkeypatch):
    """A colour + depth folder names no depth unit: `omslam objects` takes --depth-scale and --fps as
    `omslam run` does (it had neither, so it could not read such a folder). The networks read depth
    in metres, so another depth unit is predicted again, not read from the cache."""
    from omslam.objects.network import NetworkObjects
    from omslam.synth.generate import SynthConfig, generate

    data = tmp_path / "capture"
    generate(SynthConfig(scene_seed=3, frames=2, fps=2.0, width=160, height=120, layout="folder"), data)
    noc, idw = colour_weights
    argv = ["objects", str(data), "--out", str(tmp_path / "r"), "--noc-weights", str(noc), "--id-weights", str(idw)]
    res = runner.invoke(app, argv)
    assert res.exit_code == 2 and "unknown depth unit: pass --depth-scale" in res.output, res.output
    res = runner.invoke(app, [*argv, "--depth-scale", "0.001", "--fps", "2"])
    assert res.exit_code == 0, res.output
    assert len(json.loads((tmp_path / "r" / "objects" / "summary.json").read_text())["frames"]) == 2
    monkeypatch.setattr(NetworkObjects, "predict", lambda self, frames: (_ for _ in ()).throw(AssertionError))
    assert runner.invoke(app, [*argv, "--depth-scale", "0.001", "--fps", "2"]).exit_code == 0  # the cache
    assert isinstance(runner.invoke(app, [*argv, "--depth-scale", "0.002", "--fps", "2"]).exception, AssertionError)


def truth_record(frame, truth) -> dict:
    """Ground-truth objects in the network's output format (cache arrays, 32 x 32 grids)."""
    from omslam.objects.classes import SYMMETRIES
    from omslam.objects.observation import mask_box

    boxes = np.array([mask_box(o.mask) for o in truth], np.float32).reshape(-1, 4)
    uv = pixel_grid(torch.from_numpy(boxes), 32).permute(0, 2, 3, 1).numpy()
    h, w = frame.depth.shape
    ui = np.clip(np.floor(uv[..., 0]).astype(int), 0, w - 1)
    vi = np.clip(np.floor(uv[..., 1]).astype(int), 0, h - 1)
    noc = np.array(
        [np.where(o.mask[vi[k], ui[k]][..., None], o.noc[vi[k], ui[k]], 0) for k, o in enumerate(truth)], np.float32
    ).reshape(-1, 32, 32, 3)
    return {
        "classes": np.array([o.class_id for o in truth], int),
        "scores": np.ones(len(truth)),
        "boxes": boxes,
        "masks": np.array([o.mask for o in truth], bool).reshape(-1, h, w),
        "noc": noc,
        "uv": uv,
        "scales": np.array([np.abs(o.scale) for o in truth], np.float32).reshape(-1, 3),
        "symmetry": np.array([SYMMETRIES.index(o.symmetry) for o in truth], int),
        "embeddings": np.zeros((len(truth), 4)),
    }


def test_network_observations_feed_the_object_term(tiny_synth):
    """Truth written in the network's cache format (32 x 32 grid) gives the same correspondences
    as the truth itself: the grid path of sampling is right."""
    from omslam.data.open import open_sequence
    from omslam.objects.network import observations
    from omslam.objects.observation import sample
    from omslam.objects.sources import SynthTruth

    seq = open_sequence(tiny_synth)
    frame = seq[0]
    truth = SynthTruth(tiny_synth)(frame, seq.records[0].name)
    assert truth
    compared = 0
    for net_obs, gt in zip(observations(truth_record(frame, truth)), truth):
        ok_net, ok_gt = sample(net_obs, frame.depth, frame.K), sample(gt, frame.depth, frame.K)
        assert ok_net == ok_gt
        if ok_net:
            # same object pose from either sampling
            assert np.allclose(net_obs.pose[:3, 3], gt.pose[:3, 3], atol=0.02)
            compared += 1
    assert compared > 0  # at least one object survived sampling, so the poses were compared


class TruthPredictor:
    """Stands in for the NOC network to test the metric: it returns the ground truth of the frames
    evaluate_noc asks for (in its order), optionally degraded."""

    def __init__(self, ds, frames, noc_shift=0.0, class_shift=0):
        from omslam.objects.dataset import frame_truth
        from omslam.objects.evaluate import _pick

        self.conf = NOC_PRESETS["cpu_small"]
        self.training = False
        self.queue = []
        for item in _pick(ds, frames):
            frame, obs = frame_truth(ds, item)
            rec = truth_record(frame, [o for o in obs if o.mask.sum() >= 16])
            noc = np.where(np.any(rec["noc"] != 0, axis=-1, keepdims=True), rec["noc"] + noc_shift, 0)
            self.queue.append(
                {
                    "boxes": torch.from_numpy(rec["boxes"]),
                    "scores": torch.ones(len(rec["boxes"])),
                    "classes": torch.from_numpy((rec["classes"] + class_shift) % 9),
                    "noc": torch.from_numpy(noc).permute(0, 3, 1, 2).float(),
                    "pixel_grid": torch.from_numpy(rec["uv"]).permute(0, 3, 1, 2),
                    "scales": torch.from_numpy(rec["scales"]),
                    "symmetry": torch.from_numpy(rec["symmetry"]),
                }
            )

    def eval(self):
        return self

    def __call__(self, inputs, full_sizes=None):
        return [self.queue.pop(0)]


def test_noc_evaluation_scores_truth_perfectly_and_errors_as_errors(tiny_synth):
    from omslam.objects.dataset import open_dataset
    from omslam.objects.evaluate import evaluate_noc

    ds = open_dataset([tiny_synth])
    perfect = evaluate_noc(TruthPredictor(ds, 4), ds, 4)
    assert perfect["objects"] > 0 and perfect["ap50"] == pytest.approx(1.0)
    assert perfect["noc_error"] < 1e-6 and perfect["scale_error"] < 1e-6 and perfect["symmetry_accuracy"] == 1.0
    shifted = evaluate_noc(TruthPredictor(ds, 4, noc_shift=0.1), ds, 4)
    assert shifted["ap50"] == pytest.approx(1.0) and 0.05 < shifted["noc_error"] <= np.sqrt(3) * 0.1 + 1e-6
    assert evaluate_noc(TruthPredictor(ds, 4, class_shift=1), ds, 4)["ap50"] == 0.0


@pytest.mark.heavy
def test_pairs_with_network_objects(tiny_synth, tiny_weights, tmp_path):
    noc, idw = tiny_weights
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("0 1\n1 3\n")
    res = runner.invoke(
        app,
        [
            "pairs",
            str(tiny_synth),
            "--pairs",
            str(pairs),
            "--matcher",
            "sift",
            "--objects",
            "network",
            "--noc-weights",
            str(noc),
            "--id-weights",
            str(idw),
            "--cache",
            str(tmp_path / "c"),
            "--json",
            str(tmp_path / "p.json"),
        ],
    )
    assert res.exit_code == 0, res.output
    records = json.loads((tmp_path / "p.json").read_text())["pairs"]
    assert any((tmp_path / "c").glob("room-*/objects/*/*.npz")) and len(records) == 2 and "used_objects" in records[0]


@pytest.mark.heavy
def test_run_with_network_objects_end_to_end(tiny_synth, tiny_weights, tmp_path):
    noc, idw = tiny_weights
    out = tmp_path / "run"
    res = runner.invoke(
        app,
        [
            "run",
            str(tiny_synth),
            "--stride",
            "1",
            "--matcher",
            "sift",
            "--objects",
            "network",
            "--noc-weights",
            str(noc),
            "--id-weights",
            str(idw),
            "--no-mesh",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert (out / "trajectory.txt").is_file() and any((out / "objects").rglob("*.npz"))
    assert "network" in (out / "config.yaml").read_text()


def test_weights_are_hashed_again_only_when_written_again(tmp_path, monkeypatch):
    from omslam.objects import network

    path = tmp_path / "w.pth"
    path.write_bytes(b"a" * 1000)
    first = network.file_digest(path)
    monkeypatch.setattr(network, "open", None, raising=False)  # read again, it would fail
    assert network.file_digest(path) == first
    monkeypatch.undo()
    path.write_bytes(b"b" * 1000)  # in place, the same size
    assert network.file_digest(path) != first
    replaced = tmp_path / "new.pth"
    replaced.write_bytes(b"a" * 1000)
    replaced.replace(path)  # by a rename onto it, back to the first bytes
    assert network.file_digest(path) == first


def test_network_objects_without_weights_say_how_to_get_them(tiny_synth, tmp_path):
    res = runner.invoke(
        app, ["run", str(tiny_synth), "--stride", "1", "--objects", "network", "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "release" in res.output and "omslam train" in res.output


@pytest.mark.heavy
def test_cli_train_noc_runs(tiny_synth, tmp_path):
    res = runner.invoke(
        app,
        [
            "train",
            "noc",
            str(tiny_synth),
            "--out",
            str(tmp_path / "t"),
            "--iterations",
            "2",
            "--val",
            str(tiny_synth),
            "--input-scale",
            "1.0",
            "--modalities",
            "color,depth",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "ap50" in res.output and (tmp_path / "t" / "model.pth").is_file()
    net, _ = ck.load_noc(tmp_path / "t")
    assert net.conf.input_scale == 1.0 and net.conf.modalities == ("color", "depth")
    for bad in (["--backbone", "vgg"], ["--modalities", "color,thermal"]):
        res = runner.invoke(
            app, ["train", "noc", str(tiny_synth), "--out", str(tmp_path / "b"), "--iterations", "1", *bad]
        )
        assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    # a learning rate of 0 trained nothing and said nothing; the others were tracebacks
    for bad, message in (
        (["--lr", "0"], "--lr: must be a positive number, got 0.0"),
        (["--lr", "nan"], "--lr: must be a positive number, got nan"),
        (["--seed", "-1"], "--seed: must be at least 0, got -1"),
        (["--threads", "-1"], "--threads: must be at least 0, got -1"),
    ):
        res = runner.invoke(
            app, ["train", "noc", str(tiny_synth), "--out", str(tmp_path / "b"), "--iterations", "1", *bad]
        )
        assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "b").exists()
    res = runner.invoke(
        app, ["train", "noc", str(tiny_synth), "--out", str(tmp_path / "t"), "--recipe", "objectid-cpu"]
    )
    assert res.exit_code == 2


def test_train_refuses_a_folder_it_did_not_make(tiny_synth, tmp_path):
    """A user's own model.pth in --out was overwritten by the new checkpoint."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "model.pth").write_text("my model")
    for network in ("noc", "objectid"):
        res = runner.invoke(app, ["train", network, str(tiny_synth), "--out", str(mine), "--iterations", "1"])
        assert res.exit_code == 2 and "not an omslam train folder (it holds 'model.pth')" in res.output, res.output
    assert sorted(p.name for p in mine.iterdir()) == ["model.pth"] and (mine / "model.pth").read_text() == "my model"


def test_cuda_is_refused_clearly_without_a_gpu():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    from omslam.objects.network import pick_device

    with pytest.raises(OmslamError, match="no GPU"):
        pick_device("cuda")


# What ``python -m omslam ARGS`` runs (runpy's run of the package's __main__), once for each
# command line given, in one fresh interpreter: a process each spent 1 s of CPU on its imports.
MODULE_RUNS = """
import runpy, sys
for line in sys.argv[1:]:
    sys.argv = ["omslam", *line.split()]
    try:
        runpy.run_module("omslam", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        print(f"{line}: exit {e.code}", file=sys.stderr, flush=True)
"""


def test_module_entry_point_runs_the_commands():
    """``python -m omslam`` reaches each network command (a command that exists parses its own
    options: a missing required argument is a usage error naming it, not "No such command")."""
    commands = ("objects", "checkpoints check", "train noc")
    cp = subprocess.run([sys.executable, "-c", MODULE_RUNS, *commands], capture_output=True, text=True)
    assert cp.returncode == 0, cp.stderr
    said = cp.stderr
    for cmd in commands:
        own, _, said = said.partition(f"{cmd}: exit ")
        assert said.startswith("2") and "Missing argument" in own, cp.stderr
        assert "No such command" not in own


@pytest.mark.heavy
def test_training_on_scannet_layout_with_scan2cad_annotations(tmp_path):
    """A synthetic room written in the ScanNet layout, its objects written as a Scan2CAD annotation:
    `omslam train noc --scan2cad` takes its supervision from the annotation reader."""
    from scipy.spatial.transform import Rotation

    from omslam.objects.dataset import frame_truth, open_dataset
    from omslam.objects.sources import SHAPENET_CLASSES
    from omslam.synth.generate import SynthConfig, generate

    root = tmp_path / "scene0007_00"
    generate(SynthConfig(scene_seed=3, frames=3, fps=2.0, width=160, height=120, layout="scannet"), root)
    synset = {v: k for k, v in SHAPENET_CLASSES.items()}
    models = []
    for o in json.loads((root / "objects.json").read_text())["objects"]:
        x, y, z, w = Rotation.from_matrix(np.array(o["rotation"])).as_quat()
        models.append(
            {
                "catid_cad": synset[o["class"]],
                "id_cad": str(o["id"]),
                "sym": "__SYM_NONE",
                "center": [0, 0, 0],
                "bbox": (np.array(o["extent"]) / 2).tolist(),
                "trs": {"translation": o["translation"], "rotation": [w, x, y, z], "scale": [1, 1, 1]},
            }
        )
    ann = tmp_path / "full_annotations.json"
    ann.write_text(
        json.dumps(
            [
                {
                    "id_scan": root.name,
                    "aligned_models": models,
                    "trs": {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0], "scale": [1, 1, 1]},
                }
            ]
        )
    )
    ds = open_dataset([root], ann)
    _, obs = frame_truth(ds, ds.items[0])
    assert obs
    res = runner.invoke(
        app,
        # the colour branch alone: this checks where supervision comes from (a third of the checkpoint)
        ["train", "noc", str(root), "--scan2cad", str(ann), "--out", str(tmp_path / "t"), "--iterations", "2"]
        + ["--modalities", "color"],
    )
    assert res.exit_code == 0, res.output


def test_symmetric_losses_have_gradients():
    from omslam.objects.losses import symmetric_noc_l1

    pred = (torch.rand(3, 3, 8, 8) - 0.5).requires_grad_()
    loss = symmetric_noc_l1(
        pred, torch.rand(3, 3, 8, 8) - 0.5, torch.ones(3, 8, 8, dtype=torch.bool), torch.tensor([0, 1, 3])
    )
    loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_training_folders_work_as_weights(colour_weights, tmp_path):
    """--noc-weights / --id-weights accept the folder `omslam train` wrote (its model.pth)."""
    import shutil

    noc, idw = colour_weights
    for name, src in (("noc", noc), ("id", idw)):
        (tmp_path / name).mkdir()
        shutil.copy(src, tmp_path / name / "model.pth")
    assert ck.load_noc(tmp_path / "noc")[1].complete and ck.load_id(tmp_path / "id")[1].complete
    assert runner.invoke(app, ["checkpoints", "check", str(tmp_path / "noc")]).exit_code == 0
    res = runner.invoke(app, ["checkpoints", "check", str(tmp_path)])
    assert res.exit_code == 2 and "no checkpoint in this folder" in res.output
