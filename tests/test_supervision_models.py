"""The SAM and DINO paths on tiny randomly initialised transformers models saved to a temporary folder.

Random weights say nothing about quality: these tests check the plumbing (loading a local folder,
pre-processing, prompting, filtering, pooling) and the shapes, as real checkpoints would be used.
"""

from __future__ import annotations

import numpy as np
import pytest

transformers = pytest.importorskip("transformers")
torch = pytest.importorskip("torch")

from h2g_points.errors import InputError  # noqa: E402
from h2g_points.supervision.config import SupervisionConfig  # noqa: E402
from h2g_points.supervision.descriptors import dino_feature_map, leaf_descriptors  # noqa: E402
from h2g_points.supervision.pipeline import supervise_image  # noqa: E402
from h2g_points.supervision.proposals import _box_nms, _mask_boxes, sam_proposals  # noqa: E402


@pytest.fixture(scope="module")
def tiny_sam(tmp_path_factory):
    from transformers import (
        SamConfig,
        SamMaskDecoderConfig,
        SamModel,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    folder = tmp_path_factory.mktemp("sam")
    vc = SamVisionConfig(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=256,
        patch_size=16,
        output_channels=32,
        global_attn_indexes=[1],
        window_size=4,
        mlp_dim=64,
        num_pos_feats=16,
    )
    pc = SamPromptEncoderConfig(hidden_size=32, image_size=256, patch_size=16, mask_input_channels=4)
    mc = SamMaskDecoderConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_dim=64, iou_head_hidden_dim=32
    )
    cfg = SamConfig(
        vision_config=vc.to_dict(), prompt_encoder_config=pc.to_dict(), mask_decoder_config=mc.to_dict()
    )
    torch.manual_seed(0)
    SamModel(cfg).save_pretrained(folder)
    try:  # the processor (its settings are read back: mean, std)
        from transformers import SamProcessor
        from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil

        SamProcessor(
            SamImageProcessorPil(size={"longest_edge": 256}, pad_size={"height": 256, "width": 256})
        ).save_pretrained(folder)
    except ImportError:  # older transformers: the plain image processor
        from transformers import SamImageProcessor, SamProcessor

        SamProcessor(
            SamImageProcessor(size={"longest_edge": 256}, pad_size={"height": 256, "width": 256})
        ).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module", params=["dinov2", "dinov3"])
def tiny_dino(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp(request.param)
    torch.manual_seed(0)
    if request.param == "dinov2":
        c = transformers.Dinov2Config(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            patch_size=8,
            image_size=64,
        )
        transformers.Dinov2Model(c).save_pretrained(folder)
    else:
        c = transformers.DINOv3ViTConfig(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            patch_size=8,
            image_size=64,
            num_register_tokens=4,
        )
        transformers.DINOv3ViTModel(c).save_pretrained(folder)
    return folder


def image(H=120, W=160):
    rng = np.random.default_rng(0)
    img = np.full((H, W, 3), 200, np.uint8)
    img[30:90, 40:110] = (30, 90, 200)
    return np.clip(img + rng.normal(0, 5, img.shape), 0, 255).astype(np.uint8)


def sam_cfg(folder, **kw):
    base = dict(
        proposals="sam",
        sam_checkpoint=str(folder),
        sam_points_per_side=4,
        sam_points_per_batch=6,
        sam_pred_iou_thresh=-1e9,
        sam_stability_score_thresh=0.0,
        sam_box_nms_thresh=0.95,
        sam_min_mask_region_area=20,
    )
    base.update(kw)
    return SupervisionConfig(**base)


def test_sam_automatic_masks_have_the_image_size(tiny_sam):
    img = image()
    P = sam_proposals(img, sam_cfg(tiny_sam))
    masks = P.masks()
    assert masks.shape[1:] == (120, 160) and masks.dtype == bool
    assert 1 <= masks.shape[0] <= 16 * 3 and masks.reshape(len(masks), -1).any(1).all()
    # the filters work: an impossible predicted-IoU threshold keeps nothing
    assert sam_proposals(img, sam_cfg(tiny_sam, sam_pred_iou_thresh=1e9)).n_masks == 0
    # and a whole image of them still gives a (fully unlabeled) supervision
    sup = supervise_image(img, sam_cfg(tiny_sam, sam_pred_iou_thresh=1e9))
    assert sup.n_leaves == 0 and (sup.leaf_labels == -1).all() and sup.parents.shape == (0,)


def test_box_nms_keeps_no_overlapping_pair():
    masks = torch.zeros((4, 20, 20), dtype=torch.bool)
    masks[0, 2:10, 2:10] = True
    masks[1, 2:10, 3:10] = True  # nearly the same box as 0, lower score
    masks[2, 12:18, 12:18] = True
    boxes = _mask_boxes(masks)
    assert boxes[0].tolist() == [2, 2, 9, 9] and boxes[3].tolist() == [0, 0, 0, 0]
    keep = _box_nms(boxes[:3], torch.tensor([0.9, 0.8, 0.7]), 0.7)
    assert keep.tolist() == [0, 2]


def test_dino_feature_maps_and_pooled_descriptors(tiny_dino):
    img = image()
    cfg = SupervisionConfig(descriptors="dino", dino_checkpoint=str(tiny_dino), dino_max_side=64)
    feat = dino_feature_map(img, cfg)
    assert feat.shape == (6, 8, 32) and np.isfinite(feat).all()  # 64 px / patch 8, aspect kept
    labels = np.full((120, 160), -1, np.int32)
    labels[:60] = 0
    labels[60:, :80] = 1
    z = leaf_descriptors(img, labels, 2, cfg, stem="x")
    assert z.shape == (2, 32)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)
    # the pooled descriptor of the top half is the mean of the top three patch rows
    ref = feat[:3].reshape(-1, 32).mean(0)
    np.testing.assert_allclose(z[0], ref / np.linalg.norm(ref), rtol=1e-4, atol=1e-5)


def test_sam_and_dino_together(tiny_sam, tiny_dino):
    cfg = sam_cfg(tiny_sam, descriptors="dino", dino_checkpoint=str(tiny_dino), dino_max_side=64)
    sup = supervise_image(image(), cfg)
    assert sup.leaf_labels.shape == (120, 160) and sup.n_leaves >= 1


def test_missing_checkpoints_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="supervision.sam_checkpoint: expected a local SamModel folder"):
        sam_proposals(image(), sam_cfg(tmp_path / "none"))
    with pytest.raises(InputError, match="supervision.dino_checkpoint"):
        dino_feature_map(image(), SupervisionConfig(descriptors="dino", dino_checkpoint=str(tmp_path)))
