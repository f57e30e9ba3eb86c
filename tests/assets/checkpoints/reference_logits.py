"""Reference logits for tests/checkpoints.rs (needs torch, timm, torchvision, safetensors).

For each model: random weights (timm's init plus noise on every tensor, BatchNorm
statistics and GRN included, so no parameter is at a trivial value), saved with
torch.save as <name>.pth, and a random input with the model's eval-mode logits as
<name>.io.safetensors. Prints the names, one a line.
"""
import sys

import timm
import torch
import torchvision
from safetensors.torch import save_file

out = sys.argv[1]
torch.manual_seed(0)
size, classes = 64, 10
models = {
    "timm-resnet18": timm.create_model("resnet18", num_classes=classes),
    "torchvision-resnet18": torchvision.models.resnet18(num_classes=classes),
    "timm-convnextv2_atto": timm.create_model("convnextv2_atto", num_classes=classes),
    "timm-vit_tiny": timm.create_model("vit_tiny_patch16_224", num_classes=classes, img_size=size),
    "timm-tf_efficientnet_lite0": timm.create_model("tf_efficientnet_lite0", num_classes=classes),
    "torchvision-vit_tiny": torchvision.models.VisionTransformer(image_size=size, patch_size=16, num_layers=12, num_heads=3, hidden_dim=192, mlp_dim=768, num_classes=classes),
}
for name, m in models.items():
    with torch.no_grad():
        for k, v in m.state_dict().items():
            if v.dtype == torch.float32:
                v.add_(torch.randn_like(v) * 0.05)
                if k.endswith("running_var"):
                    v.abs_().add_(0.5)
    m.eval()
    x = torch.randn(2, 3, size, size)
    with torch.no_grad():
        logits = m(x)
    torch.save(m.state_dict(), f"{out}/{name}.pth")
    save_file({"input": x.contiguous(), "logits": logits.contiguous()}, f"{out}/{name}.io.safetensors")
    print(name)
