"""The PyTorch peers of `cargo bench --bench model` (run by it, one model per process).

    python3 torch_models.py PRESET BATCH SIZE REPS
    python3 torch_models.py gemm MxKxN ...

PRESET is a simgap preset: vil-t is the official VisionLSTM2 (../shared/ref/vision-lstm on
PYTHONPATH; ViL-T: dim 192, 12 block pairs, legacy norm), vit-tiny, resnet18 and
convnext-atto and efficientnet-lite0 are timm's vit_tiny_patch16_224, resnet18,
convnextv2_atto and tf_efficientnet_lite0 (TF "same" padding, as simgap's). Times REPS
inference passes and REPS training steps (forward, cross-entropy, backward, AdamW) after
one warm-up each, on random input, with 2 threads as simgap's bench, and prints one JSON
line: images/s and the process's peak resident memory. `gemm` times torch.matmul (ten
products after a warm-up) on each shape and prints the GFLOP/s, space-separated.
"""
import json
import resource
import sys
import time

import torch

torch.set_num_threads(2)
torch.manual_seed(0)
if sys.argv[1] == "gemm":
    # python3 torch_models.py gemm MxKxN ...: GFLOP/s of torch.matmul per shape, one line.
    rates = []
    for shape in sys.argv[2:]:
        m, k, n = (int(v) for v in shape.split("x"))
        a, b = torch.randn(m, k), torch.randn(k, n)
        a @ b
        t = time.perf_counter()
        for _ in range(10):
            a @ b
        rates.append(f"{2 * m * k * n * 10 / (time.perf_counter() - t) / 1e9:.1f}")
    print(" ".join(rates))
    sys.exit(0)
preset, batch, size, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
if preset == "vil-t":
    from vision_lstm import VisionLSTM2

    model = VisionLSTM2(dim=192, depth=12, patch_size=16, input_shape=(3, size, size), output_shape=(1000,), legacy_norm=True)
    peer = "official VisionLSTM2 (PyTorch)"
else:
    import timm

    name = {"vit-tiny": "vit_tiny_patch16_224", "resnet18": "resnet18", "convnext-atto": "convnextv2_atto", "efficientnet-lite0": "tf_efficientnet_lite0"}[preset]
    model = timm.create_model(name, num_classes=1000)
    peer = f"timm {name} (PyTorch)"
x = torch.randn(batch, 3, size, size)
y = torch.arange(batch) % 1000
model.eval()
with torch.no_grad():
    model(x)
    t = time.perf_counter()
    for _ in range(reps):
        model(x).sum().item()
    infer = reps * batch / (time.perf_counter() - t)
model.train()
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)


def step():
    opt.zero_grad(set_to_none=True)
    loss = torch.nn.functional.cross_entropy(model(x), y)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()


step()
t = time.perf_counter()
for _ in range(reps):
    step()
train = reps * batch / (time.perf_counter() - t)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"model": preset, "peer": peer, "torch": torch.__version__, "infer_img_s": round(infer, 2), "train_img_s": round(train, 2), "peak_rss_mib": round(peak)}))
