"""Reference logits of EfficientNet-Lite0 (PyPI's efficientnet_lite_pytorch, with the ImageNet
weights given) on random inputs at 224x224 and 224x168 (width x height; the model built for
that image size, so its static "same" padding is TensorFlow's for the input), for the parity
test. Writes OUT/lite0-<W>x<H>.safetensors with `input` and `logits`; prints the file names.

Usage: python3 reference.py WEIGHTS.pth OUT
"""
import sys
import torch
from safetensors.torch import save_file
from efficientnet_lite_pytorch import EfficientNet

weights, out = sys.argv[1], sys.argv[2]
state = torch.load(weights, weights_only=False)  # a legacy pickle: weights_only cannot read it
torch.manual_seed(3)
for w, h in [(224, 224), (224, 168)]:
    m = EfficientNet.from_name("efficientnet-lite0", image_size=[h, w], num_classes=1000)
    m.load_state_dict(state)
    m.eval()
    x = torch.randn(2, 3, h, w)
    with torch.no_grad():
        logits = m(x)
    name = f"lite0-{w}x{h}"
    save_file({"input": x.contiguous(), "logits": logits.contiguous()}, f"{out}/{name}.safetensors")
    print(name)
