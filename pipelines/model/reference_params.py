"""The reference SOLOFusion's (Divadi/SOLOFusion) parameter count per module group at its R50 config, phase 1 and 2.

Rebuilt by formula from the reference's module definitions (no mmcv / mmdet needed): configs/solofusion/
r50-fp16_phase1.py and r50-fp16_phase2.py give the sizes; each function below names the reference file and class its
count comes from. A parameter is what the module registers as a learnable weight of a layer: conv / linear weights and
biases and BatchNorm's affine weight and bias (its running statistics are buffers, not counted). The reference also
registers a few fixed tensors as ``nn.Parameter(requires_grad=False)`` (the frustum, the BEV grid, the stereo sampling
tables); they are not layers, so they stay out of the groups and are listed apart under ``fixed_nn_parameters``.
:func:`report` is the whole table: {"reference": {"phase1": {group: n}, "phase2": {...}}, "breakdown", "totals",
"fixed_nn_parameters"}; ``python benchmarks/probes/reference_params.py [--out JSON]`` prints it.
"""
from __future__ import annotations

# The R50 config's sizes (configs/solofusion/r50-fp16_phase{1,2}.py).
BEV_C = 80                                  # base_bev_channels = numC_Trans
HISTORY_CAT_NUM, HISTORY_OUT = 16, 160      # history_cat_num, history_cat_conv_out_channels
STEREO_C, STEREO_GROUPS = 64, 8             # stereo_out_feats; ViewTransformerSOLOFusion stereo_group_num default
DBOUND = (2.0, 58.0, 0.5)                   # grid_config['dbound']
IMG_IN = (256, 512, 1024, 2048)             # ResNet-50 stage outputs, the necks' in_channels
DEPTH_C = 256                               # extra_depth_net num_channels[0]
NUM_C_INPUT = 512                           # ViewTransformerLiftSplatShoot numC_input default (not set in the config)
TASKS = ((1, "car"), (2, "truck+construction_vehicle"), (2, "bus+trailer"), (1, "barrier"),
         (2, "motorcycle+bicycle"), (2, "pedestrian+traffic_cone"))
COMMON_HEADS = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}   # (channels, num_conv=2) each
SHARE_C, HEAD_C, HEAD_IN = 64, 64, 256      # share_conv_channel; SeparateHead head_conv default; 4 x 64 BEV neck
PHASES = {"phase1": {"do_history": False, "bev_in": BEV_C},   # phase 1: history fusion bypassed
          "phase2": {"do_history": True, "bev_in": HISTORY_OUT}}


def depth_bins() -> int:
    """D: the number of depth bins, len(arange(*dbound)) (view_transformer.py create_frustum)."""
    lo, hi, step = DBOUND
    return round((hi - lo) / step)


def conv(cin: int, cout: int, k: int, bias: bool, dims: int = 2) -> int:
    """A dense (transposed) convolution's weight (cin * cout * k^dims) plus its bias; also nn.Linear at k = 1."""
    return cin * cout * k ** dims + (cout if bias else 0)


def bn(c: int) -> int:
    """BatchNorm{1,2,3}d's affine weight and bias (running mean / var are buffers)."""
    return 2 * c


# ---- image encoder ------------------------------------------------------------------------------------------------

def bottleneck(cin: int, planes: int, downsample: bool) -> int:
    """mmdet/models/backbones/resnet.py Bottleneck (expansion 4): 1x1, 3x3, 1x1 convs without bias, each + BN; the
    first block of a stage has a 1x1 conv + BN projection."""
    out = conv(cin, planes, 1, False) + conv(planes, planes, 3, False) + conv(planes, 4 * planes, 1, False)
    proj = conv(cin, 4 * planes, 1, False) + bn(4 * planes) if downsample else 0
    return out + bn(planes) * 2 + bn(4 * planes) + proj


def img_backbone() -> int:
    """img_backbone: mmdet ResNet depth=50 (mmdet/models/backbones/resnet.py ResNet): a 7x7 stem + BN, then stages of
    (3, 4, 6, 3) Bottlenecks at planes 64..512; no fc. Equals torchvision resnet50 without fc."""
    n, cin = conv(3, 64, 7, False) + bn(64), 64
    for planes, blocks in ((64, 3), (128, 4), (256, 6), (512, 3)):
        n += bottleneck(cin, planes, True) + (blocks - 1) * bottleneck(4 * planes, planes, False)
        cin = 4 * planes
    return n


def fpn_level(cin: int, cout: int, stride: float) -> int:
    """One SECONDFPN deblock (mmdet3d/models/necks/second_fpn.py): a k = stride deconv (stride >= 1) or a k = 1/stride
    strided conv (stride < 1), both bias=False, then BN."""
    k = int(stride) if stride >= 1 else round(1 / stride)
    return conv(cin, cout, k, False) + bn(cout)


def second_fpn(ins, strides, outs, final_dim: int | None = None) -> int:
    """SECONDFPN (second_fpn.py): one deblock per level; with final_conv_feature_dim, a 3x3 conv to sum(outs) // 2
    + BN, then a 1x1 conv to final_conv_feature_dim, both bias=False."""
    n = sum(fpn_level(i, o, s) for i, s, o in zip(ins, strides, outs))
    if final_dim is not None:
        c = sum(outs)
        n += conv(c, c // 2, 3, False) + bn(c // 2) + conv(c // 2, final_dim, 1, False)
    return n


def img_neck() -> int:
    """img_neck: SECONDFPN 4 x 128 at upsample_strides (0.25, 0.5, 1, 2), all levels to stride 16, concatenated."""
    return second_fpn(IMG_IN, (0.25, 0.5, 1, 2), (128,) * 4)


def stereo_neck() -> int:
    """stereo_neck (solofusion.py SOLOFusion, built when do_history_stereo_fusion): SECONDFPN 4 x 64 at
    strides (1, 2, 4, 8), all to stride 4, with final_conv_feature_dim = 64."""
    return second_fpn(IMG_IN, (1, 2, 4, 8), (STEREO_C,) * 4, final_dim=STEREO_C)


# ---- depth net (mmdet3d/models/necks/view_transformer_solofusion.py ViewTransformerSOLOFusion) -----------------

def basic_block(cin: int, cout: int) -> int:
    """mmdet/models/backbones/resnet.py BasicBlock: two 3x3 convs without bias, each + BN (the projection is apart)."""
    return conv(cin, cout, 3, False) + bn(cout) + conv(cout, cout, 3, False) + bn(cout)


def bevdet_stage(cin: int, cout: int, blocks: int) -> int:
    """One ResNetForBEVDet stage (mmdet3d/models/backbones/resnet.py, block_type 'Basic'): the first BasicBlock's
    downsample is a plain nn.Conv2d(cin, cout, 3, stride, 1), with bias and no norm, even at stride 1 and cin = cout."""
    return basic_block(cin, cout) + conv(cin, cout, 3, True) + (blocks - 1) * basic_block(cout, cout)


def resnet_for_bevdet(cin: int, layers, channels) -> int:
    """ResNetForBEVDet (mmdet3d/models/backbones/resnet.py): its stages in a row."""
    n = 0
    for blocks, cout in zip(layers, channels):
        n, cin = n + bevdet_stage(cin, cout, blocks), cout
    return n


def se_module() -> int:
    """view_transformer.py SELikeModule(512, feat_channel=256): 1x1 input_conv with bias; fc = BN1d(33) + Linear(33,
    256) on the 33 camera parameters (intrinsics 9, post_rots 9, post_trans 3, rots 9, trans 3)."""
    return conv(NUM_C_INPUT, DEPTH_C, 1, True) + bn(33) + conv(33, DEPTH_C, 1, True)


def dcn() -> int:
    """ViewTransformerSOLOFusion.dcn: ONE build_conv_layer(DCNv2) = mmcv ModulatedDeformConv2dPack(256, 256, 3,
    bias=False) after the extra_depthnet's 3 blocks, + BN2d. Its conv_offset is a 3x3 conv with bias predicting
    deform_groups * 3 * k * k = 27 channels (2 * 9 offsets + 9 masks)."""
    return conv(DEPTH_C, DEPTH_C, 3, False) + conv(DEPTH_C, 3 * 9, 3, True) + bn(DEPTH_C)


def depth_net() -> dict[str, int]:
    """The view transformer's learnable layers: SE, extra_depthnet (ResNetForBEVDet(256, [3], [256], [1])), dcn,
    depthnet 1x1 256 -> D with bias, featnet (context) 1x1 512 -> 80 with bias. The parent's depthnet (512 -> D + 80)
    is overwritten by the child's, so it does not count."""
    return {"se": se_module(), "extra_depthnet": resnet_for_bevdet(DEPTH_C, [3], [DEPTH_C]), "dcn": dcn(),
            "depthnet": conv(DEPTH_C, depth_bins(), 1, True), "featnet": conv(NUM_C_INPUT, BEV_C, 1, True)}


def similarity_net() -> int:
    """ViewTransformerSOLOFusion.similarity_net: ConvModule Conv3d 1x1x1 8 -> 16 and 16 -> 8 (bias='auto' = none,
    BN3d follows), then nn.Conv3d 8 -> 1 with bias."""
    return (conv(STEREO_GROUPS, 16, 1, False, 3) + bn(16) + conv(16, 8, 1, False, 3) + bn(8)
            + conv(8, 1, 1, True, 3))


# ---- BEV side (mmdet3d/models/detectors/solofusion.py SOLOFusion) ---------------------------------------------------

def pre_process() -> int:
    """pre_process_net: ResNetForBEVDet(80, num_layer [2], channels [80], stride [1]), per frame before fusion."""
    return resnet_for_bevdet(BEV_C, [2], [BEV_C])


def embed() -> int:
    """SOLOFusion.embed (built unconditionally, applied after pre_process): 2 x (1x1 conv 80 -> 80 with bias + BN)."""
    return 2 * (conv(BEV_C, BEV_C, 1, True) + bn(BEV_C))


def history_fusion() -> dict[str, int]:
    """Only with do_history (phase 2): history_keyframe_time_conv 1x1 (80 + 1) -> 80 + BN on each frame with its time
    offset channel; history_keyframe_cat_conv 1x1 80 * (16 + 1) -> 160 + BN on the concatenation; convs with bias."""
    return {"time_conv": conv(BEV_C + 1, BEV_C, 1, True) + bn(BEV_C),
            "cat_conv": conv(BEV_C * (HISTORY_CAT_NUM + 1), HISTORY_OUT, 1, True) + bn(HISTORY_OUT)}


def bev_backbone(cin: int) -> int:
    """img_bev_encoder_backbone: ResNetForBEVDet(cin, num_layer [2, 2, 2] and stride [2, 2, 2] (defaults), channels
    (160, 320, 640)); cin is bev_encoder_in_channels: 80 in phase 1, 160 in phase 2."""
    return resnet_for_bevdet(cin, [2, 2, 2], [2 * BEV_C, 4 * BEV_C, 8 * BEV_C])


def bev_neck(cin: int) -> int:
    """img_bev_encoder_neck: SECONDFPN in (cin, 160, 320, 640), strides (1, 2, 4, 8), 4 x 64 out, no final conv."""
    return second_fpn((cin, 160, 320, 640), (1, 2, 4, 8), (64,) * 4)


def separate_branch(out_c: int) -> int:
    """One SeparateHead head (mmdet3d/models/dense_heads/centerpoint_head.py), num_conv 2, final_kernel 3: ConvModule
    3x3 64 -> 64 (bias='auto' = none, BN2d) then a 3x3 conv 64 -> out_c with bias."""
    return conv(SHARE_C, HEAD_C, 3, False) + bn(HEAD_C) + conv(HEAD_C, out_c, 3, True)


def task_head(num_cls: int) -> int:
    """One task's SeparateHead: the common heads (reg 2, height 1, dim 3, rot 2, vel 2) plus heatmap (num_cls)."""
    return sum(separate_branch(c) for c in COMMON_HEADS.values()) + separate_branch(num_cls)


def center_head() -> dict[str, int]:
    """pts_bbox_head: CenterHead (centerpoint_head.py): shared_conv ConvModule 3x3 256 -> 64 (no bias, BN2d), then
    one SeparateHead per task of the config's 6."""
    head = {"shared_conv": conv(HEAD_IN, SHARE_C, 3, False) + bn(SHARE_C)}
    head.update({f"task{i} ({names})": task_head(n) for i, (n, names) in enumerate(TASKS)})
    return head


# ---- the whole -------------------------------------------------------------------------------------------------------

def breakdown(phase: str) -> dict[str, dict[str, int]]:
    """The groups with sub-parts, at one phase."""
    parts = {"depth_net": depth_net(), "pts_bbox_head": center_head()}
    if PHASES[phase]["do_history"]:
        parts["history_fusion"] = history_fusion()
    return parts


def groups(phase: str) -> dict[str, int]:
    """Parameter count per module group at one phase (history_fusion only in phase 2)."""
    cin, parts = PHASES[phase]["bev_in"], breakdown(phase)
    out = {"img_backbone": img_backbone(), "img_neck": img_neck(), "stereo_neck": stereo_neck(),
           "depth_net": sum(parts["depth_net"].values()), "similarity_net": similarity_net(),
           "pre_process": pre_process(), "embed": embed()}
    if "history_fusion" in parts:
        out["history_fusion"] = sum(parts["history_fusion"].values())
    out.update(img_bev_encoder_backbone=bev_backbone(cin), img_bev_encoder_neck=bev_neck(cin))
    return {**out, "pts_bbox_head": sum(parts["pts_bbox_head"].values())}


def fixed_nn_parameters() -> dict[str, int]:
    """Fixed tensors registered as nn.Parameter(requires_grad=False), both phases: view_transformer.py frustum
    (D x 16 x 44 x 3 at stride 16 of 256 x 704) and dx / bx / nx (3 each); view_transformer_solofusion.py
    log_inv_gaussians (D x D) and bin_centers (D)."""
    d = depth_bins()
    return {"frustum": d * (256 // 16) * (704 // 16) * 3, "dx_bx_nx": 9, "log_inv_gaussians": d * d,
            "bin_centers": d}


def stem_frozen() -> int:
    """img_backbone frozen_stages=0: mmdet ResNet._freeze_stages sets requires_grad False on the stem (conv1, norm1)."""
    return conv(3, 64, 7, False) + bn(64)


def totals() -> dict:
    """Per phase: the groups' sum, in millions, that sum less the frozen stem (trainable), and that sum with the fixed
    nn.Parameters (what sum(p.numel() for p in model.parameters()) would print)."""
    fixed, out = sum(fixed_nn_parameters().values()), {}
    for phase in PHASES:
        n = sum(groups(phase).values())
        out[phase] = {"params": n, "millions": round(n / 1e6, 3), "requires_grad": n - stem_frozen(),
                      "with_fixed_nn_parameters": n + fixed}
    return out


def report() -> dict:
    """The whole JSON document."""
    return {"reference": {phase: groups(phase) for phase in PHASES},
            "breakdown": {phase: breakdown(phase) for phase in PHASES},
            "totals": totals(), "fixed_nn_parameters": fixed_nn_parameters(), "stem_frozen": stem_frozen(),
            "source": "github.com/Divadi/SOLOFusion configs/solofusion/r50-fp16_phase{1,2}.py"}

