# Writes the small PyTorch checkpoints tests/pickle.rs reads (needs torch; the files are
# checked in, so the tests do not): the same state dict, under "state_dict" beside
# non-tensor entries, in torch.save's zip layout (protocols 2 and 4) and its legacy layout.
#   python3 tests/assets/pickles/make.py tests/assets/pickles
import collections, sys, torch

out = sys.argv[1] if len(sys.argv) > 1 else "."
sd = collections.OrderedDict()
sd["t"] = torch.arange(6, dtype=torch.float32).reshape(2, 3).t()  # (3, 2), stride (1, 3)
sd["steps"] = torch.tensor(7, dtype=torch.int64)  # 0-d, like num_batches_tracked
sd["slice"] = torch.arange(10, dtype=torch.float32)[2:8:2]  # offset 2, stride 2
sd["expanded"] = torch.tensor([5.0]).expand(3)  # stride 0
sd["half"] = torch.tensor([1.5, -2.0], dtype=torch.float16)
sd["bf"] = torch.tensor([0.5, 3.0], dtype=torch.bfloat16)
sd["double"] = torch.tensor([1e-300, 2.0], dtype=torch.float64)
sd["mask"] = torch.tensor([True, False, True])
sd["i32"] = torch.tensor([-3, 4], dtype=torch.int32)
sd["i16"] = torch.tensor([-300, 5], dtype=torch.int16)
sd["i8"] = torch.tensor([-1, 2], dtype=torch.int8)
sd["u8"] = torch.tensor([0, 255], dtype=torch.uint8)
sd["p"] = torch.nn.Parameter(torch.full((2,), 0.25))
sd["block"] = {"w": torch.tensor([[1.0, 2.0]])}  # nested: "block.w"
ckpt = {"state_dict": sd, "epoch": 3, "optimizer": {"lr": 0.1, "betas": (0.9, 0.999)}}
torch.save(ckpt, f"{out}/zip.pth")
torch.save(ckpt, f"{out}/zip_p4.pth", pickle_protocol=4)
torch.save(ckpt, f"{out}/legacy.pth", _use_new_zipfile_serialization=False)
