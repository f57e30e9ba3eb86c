"""Writes the committed name lists of foreign checkpoints (tests/model.rs reads them).

Each line: stored name, shape (comma-separated), dtype, and the simgap parameter the
tensor must land on ('-' for buffers that carry no weights). Made with timm 1.0.31 and
torchvision 0.29.2 (PyTorch 2.15, CPU); the EfficientNet list with timm 1.0.32 and PyPI's
efficientnet_lite_pytorch 0.1.0 (PyTorch 2.16):

    python3 tests/assets/checkpoints/make_lists.py tests/assets/checkpoints

The simgap names are derived here independently of the Rust renaming: identity for the
families whose names simgap shares, timm's own checkpoint_filter_fn (official -> timm)
checked in reverse for ConvNeXt V2, and torchvision's module layout for its ViT.
"""
import re
import sys

import timm
import torch
import torchvision

out = sys.argv[1]


def write(name, sd, simgap):
    with open(f"{out}/{name}.tsv", "w") as f:
        f.write(f"# {name}: made by make_lists.py (timm {timm.__version__}, torchvision {torchvision.__version__})\n")
        for k, v in sd.items():
            dtype = {torch.float32: "f32", torch.int64: "i64"}[v.dtype]
            f.write(f"{k}\t{','.join(map(str, v.shape))}\t{dtype}\t{simgap(k)}\n")


def native(k):
    return "-" if k.endswith("num_batches_tracked") else k


write("timm-resnet18", timm.create_model("resnet18").state_dict(), native)
write("torchvision-resnet18", torchvision.models.resnet18().state_dict(), native)
write("timm-vit_tiny_patch16_224", timm.create_model("vit_tiny_patch16_224").state_dict(), native)

# ConvNeXt V2: timm names back to the official ones; timm's own filter must map them forward.
timm_cnx = timm.create_model("convnextv2_atto")
sd = timm_cnx.state_dict()


def official(k):
    k = k.replace("stem.", "downsample_layers.0.")
    k = re.sub(r"stages\.([0-9]+)\.downsample\.([0-9]+)", r"downsample_layers.\1.\2", k)
    k = re.sub(r"stages\.([0-9]+)\.blocks\.([0-9]+)", r"stages.\1.\2", k)
    k = k.replace("conv_dw", "dwconv").replace("mlp.fc", "pwconv")
    k = k.replace("mlp.grn.weight", "grn.gamma").replace("mlp.grn.bias", "grn.beta")
    k = k.replace("head.norm.", "norm.").replace("head.fc.", "head.")
    return k


def official_shape(k, v):
    return v.reshape(1, 1, 1, -1) if ".grn." in k else v


fb = {official(k): official_shape(official(k), v) for k, v in sd.items()}
back = timm.models.convnext.checkpoint_filter_fn(fb, timm_cnx)
assert list(back) == list(sd) and all(back[k].shape == sd[k].shape for k in sd), "the official names do not map back"
write("timm-convnextv2_atto", sd, official)

# torchvision's VisionTransformer at ViT-Tiny's size (torchvision ships no ViT-Tiny).
tv = torchvision.models.VisionTransformer(image_size=224, patch_size=16, num_layers=12, num_heads=3, hidden_dim=192, mlp_dim=768)


def tv_vit(k):
    fixed = {"class_token": "cls_token", "encoder.pos_embedding": "pos_embed", "conv_proj.weight": "patch_embed.proj.weight", "conv_proj.bias": "patch_embed.proj.bias",
             "encoder.ln.weight": "norm.weight", "encoder.ln.bias": "norm.bias", "heads.head.weight": "head.weight", "heads.head.bias": "head.bias"}
    if k in fixed:
        return fixed[k]
    m = re.fullmatch(r"encoder\.layers\.encoder_layer_(\d+)\.(.+)", k)
    i, rest = m.group(1), m.group(2)
    parts = {"ln_1": "norm1", "ln_2": "norm2", "self_attention.out_proj": "attn.proj", "mlp.0": "mlp.fc1", "mlp.3": "mlp.fc2"}
    if rest.startswith("self_attention.in_proj_"):
        return f"blocks.{i}.attn.qkv.{rest.rsplit('_', 1)[1]}"
    module, param = rest.rsplit(".", 1)
    return f"blocks.{i}.{parts[module]}.{param}"


write("torchvision-vit_tiny", tv.state_dict(), tv_vit)

# timm's tf_efficientnet_lite0: its names in module order beside those of the reference
# architecture of the PyPI weights (efficientnet_lite_pytorch, efficientnet_pytorch's names),
# which list the same tensors in the same order (checked by shape, pair by pair).
from efficientnet_lite_pytorch import EfficientNet

sd = timm.create_model("tf_efficientnet_lite0").state_dict()
ref = [k for k in EfficientNet.from_name("efficientnet-lite0").state_dict()]
ref_sd = EfficientNet.from_name("efficientnet-lite0").state_dict()
assert len(ref) == len(sd) and all(ref_sd[r].shape == v.shape for r, v in zip(ref, sd.values())), "the two layouts differ"
to_ref = dict(zip(sd, ref))
write("timm-tf_efficientnet_lite0", sd, lambda k: native(to_ref[k]))
