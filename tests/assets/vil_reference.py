"""Writes a small official VisionLSTM2 (../shared/ref/vision-lstm) with random weights,
and its logits and parameter gradients on a fixed input, for tests/model.rs's parity test.

    python3 vil_reference.py OUT_DIR

OUT_DIR/vil.pth: the state_dict (torch.save); OUT_DIR/vil.io.safetensors: `input`
(2, 3, 32, 32), `weight` (2, 10), `logits` (2, 10) and `grad.NAME` for every parameter:
the gradient of sum(logits * weight). Every parameter is drawn at random (the official
initialisation leaves many at zero, which would hide a wrong term).
"""
import sys

import torch
from safetensors.torch import save_file
from vision_lstm import VisionLSTM2

out = sys.argv[1]
torch.manual_seed(0)
model = VisionLSTM2(dim=32, depth=2, patch_size=8, input_shape=(3, 32, 32), output_shape=(10,), legacy_norm=True)
with torch.no_grad():
    for name, p in model.named_parameters():
        scale = 0.5 if p.ndim == 1 else 1.0 / max(1, p[0].numel()) ** 0.5
        p.copy_(torch.randn_like(p) * scale)
        if "fgate.bias" in name:
            p.add_(3.0)
x = torch.randn(2, 3, 32, 32)
w = torch.randn(2, 10)
model.eval()
logits = model(x)
(logits * w).sum().backward()
tensors = {"input": x, "weight": w, "logits": logits.detach()}
tensors.update({f"grad.{n}": p.grad.contiguous() for n, p in model.named_parameters()})
torch.save(model.state_dict(), f"{out}/vil.pth")
save_file(tensors, f"{out}/vil.io.safetensors")
print(len(list(model.named_parameters())))
