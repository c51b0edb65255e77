"""`geosem targets` end to end with tiny random teachers saved to disk (the real loading paths)."""

from __future__ import annotations

import json
import sys
import textwrap

import cv2
import numpy as np
import pytest

from geosem.cli import main
from geosem.data import targets as T

PANOS = ["NewYork/panorama/p0,40.7,-74.0,.jpg", "NewYork/panorama/p1,40.7,-74.0,.jpg",
         "Seattle/panorama/p2,47.6,-122.3,.jpg"]
TILES = ["NewYork/satellite/satellite_40.7_-74.0.png", "Seattle/satellite/satellite_47.6_-122.3.png"]
FRAMES = ["raw_data/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000000.png",
          "raw_data/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000001.png"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models on a shared 2-core machine: threads only add contention."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _env(tmp_path, monkeypatch):
    monkeypatch.setenv("GEOSEM_CACHE", str(tmp_path / "hash_cache"))
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)


def _write_images(root, rels, hw, seed=0):
    rng = np.random.default_rng(seed)
    for rel in rels:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), rng.integers(0, 255, (*hw, 3), dtype=np.uint8))


@pytest.fixture
def vigor(tmp_path):
    root = tmp_path / "VIGOR"
    _write_images(root, PANOS, (32, 64))
    _write_images(root, TILES, (40, 40))
    return root


@pytest.fixture
def kitti(tmp_path):
    root = tmp_path / "KITTI"
    _write_images(root, FRAMES, (24, 80))
    calib = root / "raw_data/2011_09_26/calib_cam_to_cam.txt"
    calib.write_text("P_rect_02: 40.0 0 39.5 0 0 40.0 11.5 0 0 0 1 0\n")
    return root


@pytest.fixture(scope="module")
def dav2_weights(tmp_path_factory):
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(0)
    cfg = DepthAnythingConfig(
        backbone_config=Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                                     intermediate_size=64, out_indices=[1, 2, 3, 4],
                                     reshape_hidden_states=False),
        reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16)
    path = tmp_path_factory.mktemp("dav2")
    DepthAnythingForDepthEstimation(cfg).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def sam3_weights(tmp_path_factory):
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Sam3Config, Sam3Model
    from transformers.models.sam3.configuration_sam3 import Sam3VisionConfig, Sam3ViTConfig

    torch.manual_seed(0)
    vit = Sam3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                        image_size=224, patch_size=14, window_size=8, global_attn_indexes=[0, 1])
    vis = Sam3VisionConfig(backbone_config=vit, fpn_hidden_size=32, scale_factors=[2.0, 1.0],
                           backbone_feature_sizes=[[32, 32], [16, 16]])
    small = dict(hidden_size=32, num_layers=1, num_attention_heads=2, intermediate_size=64)
    cfg = Sam3Config(
        vision_config=vis,
        text_config=dict(vocab_size=1000, hidden_size=32, intermediate_size=64, projection_dim=32,
                         num_hidden_layers=1, num_attention_heads=2, max_position_embeddings=32,
                         bos_token_id=2, eos_token_id=3, pad_token_id=0),
        geometry_encoder_config=small, detr_encoder_config=small,
        detr_decoder_config=dict(small, num_queries=5),
        mask_decoder_config=dict(hidden_size=32, num_upsampling_stages=2, num_attention_heads=2))
    path = tmp_path_factory.mktemp("sam3")
    Sam3Model(cfg).save_pretrained(path)
    words = ["[PAD]", "[UNK]", "<s>", "</s>", "road", "sidewalk", "pavement", "parking", "lot",
             "building", "house", "roof", "tree", "grass", "vegetation"]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]").save_pretrained(path)
    return path


FAKE_DA2 = textwrap.dedent('''
    import torch

    class SphereViT(torch.nn.Module):
        """A DA^2-like stand-in: images [B, 3, H, W] in [0, 1] -> distance [B, H, W] (P98 = 1)."""

        def __init__(self, config):
            super().__init__()
            self.gain = float(config["gain"])
            self.conv = torch.nn.Conv2d(3, 1, 3, padding=1)

        def forward(self, images):
            d = torch.exp(self.gain * self.conv(images))[:, 0].float()
            return d / torch.quantile(d.flatten(1), 0.98, dim=1)[:, None, None]
''')


@pytest.fixture
def da2(tmp_path):
    import torch
    from safetensors.torch import save_file

    src = tmp_path / "DA-2" / "src"
    (src / "da2" / "model").mkdir(parents=True)
    (src / "da2" / "__init__.py").write_text("")
    (src / "da2" / "model" / "__init__.py").write_text("")
    (src / "da2" / "model" / "spherevit.py").write_text(FAKE_DA2)
    weights = tmp_path / "da2_weights"
    weights.mkdir()
    (weights / "config.json").write_text(json.dumps({"gain": 0.5}))
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 1, 3, padding=1)
    state = {f"conv.{k}": v.contiguous() for k, v in conv.state_dict().items()}
    save_file(state, str(weights / "model.safetensors"))
    yield src, weights
    for name in [m for m in sys.modules if m == "da2" or m.startswith("da2.")]:
        del sys.modules[name]
    if str(src) in sys.path:
        sys.path.remove(str(src))


def _dav2_sat(weights) -> list[str]:
    return ["--dataset", "vigor", "--teacher", "dav2", "--weights", str(weights), "--input-size", "56", "56"]


def _targets(root, *args) -> int:
    return main(["targets", "--root", str(root), "--device", "cpu", "--no-progress", *args])


def _load_all(root, kind, rels):
    """Every file through the loader's path: read_target checked against the manifest hash."""
    man = T.read_manifest(root / "targets", kind)
    assert man["n_files"] == len(rels)
    return [T.read_target(root / "targets", kind, rel, expect_hash=man["config_hash"]) for rel in rels]


def test_dav2_satellite_height(vigor, dav2_weights, capsys):
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "dav2", "--weights", str(dav2_weights),
                    "--input-size", "70", "70", "--store-size", "20", "20") == 0
    for t in _load_all(vigor, "sat_height", TILES):
        assert t["height"].shape == (20, 20) and 0 <= t["height"].min() and t["height"].max() <= 1
        assert t["height"].max() > 0.5 and np.all(np.diff(t["raw_percentiles"]) >= 0)
    assert "2 written" in capsys.readouterr().out
    prov = T.read_target_provenance(vigor / "targets", "sat_height", TILES[0])
    assert prov.producer == "depth-anything-v2" and prov.input_size == [70, 70]
    assert len(prov.weights_sha256) == 64


def test_resume_skips_and_foreign_config_refused(vigor, dav2_weights, capsys):
    args = _dav2_sat(dav2_weights)
    assert _targets(vigor, *args) == 0
    path = T.target_path(vigor / "targets", "sat_height", TILES[0])
    mtime = path.stat().st_mtime_ns
    capsys.readouterr()
    assert _targets(vigor, *args) == 0
    assert "0 written, 2 already present" in capsys.readouterr().out and path.stat().st_mtime_ns == mtime
    other = args[:-2] + ["70", "70"]
    assert _targets(vigor, *other) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "input_size" in err and "--allow-foreign" in err
    old_hash = T.read_manifest(vigor / "targets", "sat_height")["config_hash"]
    assert _targets(vigor, *other, "--allow-foreign") == 0
    assert "2 written" in capsys.readouterr().out
    with pytest.raises(ValueError, match="foreign target"):
        T.read_target(vigor / "targets", "sat_height", TILES[0], expect_hash=old_hash)


def test_two_shards_merge_the_manifest(vigor, dav2_weights, monkeypatch, capsys):
    args = _dav2_sat(dav2_weights)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "t1")
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("LOCAL_RANK", str(rank))
        assert _targets(vigor, *args) == 0
        out = capsys.readouterr().out
        assert "1 written" in out and (("manifest written" in out) == (rank == 1))
    _load_all(vigor, "sat_height", TILES)
    assert not list((vigor / "targets" / "sat_height").glob(".shard-*"))


def test_sam3_panorama_and_satellite(vigor, sam3_weights, tmp_path):
    w = str(sam3_weights)
    prompts = tmp_path / "prompts.yaml"
    prompts.write_text("paved: [road]\nbuilding: [house]\nvegetation: [tree]\n")
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "sam3", "--weights", w, "--tiles", "3",
                    "--store-size", "16", "32", "--prompts", str(prompts)) == 0
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "sam3", "--weights", w, "--view", "sat") == 0
    for kind, rels, shape in (("grd_sem", PANOS, (3, 16, 32)), ("sat_sem", TILES, (3, 512, 512))):
        for t in _load_all(vigor, kind, rels):
            p = t["probs"].astype(np.float32)
            assert p.shape == shape and p.min() >= 0 and p.sum(0).max() <= 1.0 + 2e-3 and p.max() > 0
    prov = T.read_target_provenance(vigor / "targets", "grd_sem", PANOS[0])
    assert prov.prompts == {"paved": ["road"], "building": ["house"], "vegetation": ["tree"]}
    assert prov.extra["tiles"] == 3 and prov.input_size == [224, 224]
    sat = T.read_target_provenance(vigor / "targets", "sat_sem", TILES[0])
    assert sat.prompts["paved"] == ["road", "sidewalk", "pavement", "parking lot"]


def test_da2_from_source_path(vigor, da2):
    src, weights = da2
    assert _targets(vigor, "--dataset", "vigor", "--teacher", "da2", "--weights", str(weights),
                    "--source", str(src), "--input-size", "32", "64", "--store-size", "16", "32") == 0
    for t in _load_all(vigor, "grd_depth", PANOS):
        assert t["depth_m"].shape == (16, 32) and t["scale"][0] > 0 and t["valid"].any()
        assert (t["depth_m"][t["valid"] == 0] == 0).all() and t["depth_m"].max() <= 100.0
    prov = T.read_target_provenance(vigor / "targets", "grd_depth", PANOS[0])
    assert prov.producer == "da2-spherevit" and prov.extra["cam_height_m"] == 2.5


def test_dav2_kitti_pinhole_depth(kitti, dav2_weights):
    assert _targets(kitti, "--dataset", "kitti", "--teacher", "dav2", "--view", "grd",
                    "--weights", str(dav2_weights), "--input-size", "28", "84") == 0
    for t in _load_all(kitti, "grd_depth", FRAMES):
        assert t["depth_m"].shape == (24, 80) and t["scale"][0] > 0  # stored at the native size
    prov = T.read_target_provenance(kitti / "targets", "grd_depth", FRAMES[0])
    assert prov.extra["cam_height_m"] == 1.65


def _err(capsys) -> str:
    return capsys.readouterr().err


def test_bad_inputs(vigor, kitti, dav2_weights, sam3_weights, da2, tmp_path, monkeypatch, capsys):
    from geosem.teachers import weights

    src, da2_w = da2
    base = ["--dataset", "vigor", "--teacher"]
    assert _targets(vigor, *base, "dav2", "--weights", str(tmp_path / "none")) == 2
    assert "does not exist" in _err(capsys)
    assert _targets(vigor, *base, "sam3", "--weights", str(dav2_weights)) == 2
    assert "model_type 'depth_anything', expected one of ['sam3', 'sam3_video']" in _err(capsys)
    monkeypatch.setattr(weights, "_installed", lambda name: False)
    assert _targets(vigor, *base, "sam3", "--weights", str(sam3_weights)) == 2
    assert "pip install 'geosem[models]'" in _err(capsys)
    monkeypatch.undo()
    monkeypatch.setenv("GEOSEM_CACHE", str(tmp_path / "hash_cache"))
    assert _targets(vigor, *base, "da2", "--weights", str(da2_w), "--source", str(tmp_path / "nosrc")) == 2
    assert "github.com/EnVision-Research/DA-2" in _err(capsys)
    assert _targets(vigor, *base, "da2", "--weights", str(da2_w), "--source", str(src),
                    "--entry", "da2.model.spherevit:Nope") == 2
    assert "has no attribute 'Nope'" in _err(capsys)
    assert _targets(kitti, "--dataset", "kitti", "--teacher", "da2", "--weights", str(da2_w),
                    "--source", str(src)) == 2
    assert "is for panoramas" in _err(capsys)
    (vigor / TILES[1]).write_bytes(b"not a png")
    args = [*base, "dav2", "--weights", str(dav2_weights), "--input-size", "56", "56"]
    assert _targets(vigor, *args) == 2
    assert "satellite_47.6_-122.3.png: cannot decode the image" in _err(capsys)
    assert _targets(vigor, *args, "--skip-bad") == 0  # the first tile was written before the failure
    assert "0 written, 1 already present, 1 unreadable" in capsys.readouterr().out
