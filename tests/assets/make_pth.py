import sys, types, pickle, zipfile, io, struct, collections
# A PyTorch-format checkpoint written without torch: the zip layout torch.save uses
# (archive/data.pkl + archive/data/<key>), with tensors rebuilt by
# torch._utils._rebuild_tensor_v2 from persistent storages.
torch = types.ModuleType("torch"); utils = types.ModuleType("torch._utils")
sys.modules["torch"] = torch; sys.modules["torch._utils"] = utils
def _rebuild_tensor_v2(*a): pass
utils._rebuild_tensor_v2 = _rebuild_tensor_v2
class FloatStorage: pass
class LongStorage: pass
FloatStorage.__module__ = "torch"; torch.FloatStorage = FloatStorage
LongStorage.__module__ = "torch"; torch.LongStorage = LongStorage
_rebuild_tensor_v2.__module__ = "torch._utils"
class T:
    def __init__(self, key, shape, n, storage): self.key, self.shape, self.n, self.storage = key, shape, n, storage
    def __reduce__(self):
        stride = []; s = 1
        for d in reversed(self.shape): stride.insert(0, s); s *= d
        return (_rebuild_tensor_v2, (("storage", self.storage, self.key, "cpu", self.n), 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict()))
class P(pickle.Pickler):
    def persistent_id(self, obj):
        return obj if isinstance(obj, tuple) and len(obj) == 5 and obj[0] == "storage" else None
src, out = sys.argv[1], sys.argv[2]
# Where the state dict goes: under "state_dict" (default), under "model", or "none" (the
# state dict itself is the pickled object).
wrap = sys.argv[3] if len(sys.argv) > 3 else "state_dict"
# Input: a simple binary dump "name\tshape[\tdtype]\n" + little-endian values (f32, or
# i64 with dtype "i64"), written by the test.
tensors = []
with open(src, "rb") as f:
    while True:
        line = f.readline()
        if not line: break
        name, shape, *dtype = line.decode().rstrip("\n").split("\t")
        storage, size = (LongStorage, 8) if dtype == ["i64"] else (FloatStorage, 4)
        shape = [int(x) for x in shape.split(",")] if shape else []
        n = 1
        for d in shape: n *= d
        data = f.read(size * n)
        tensors.append((name, shape, n, data, storage))
sd = collections.OrderedDict()
with zipfile.ZipFile(out, "w") as z:
    for i, (name, shape, n, data, storage) in enumerate(tensors):
        sd[name] = T(str(i), shape, n, storage)
        z.writestr(f"archive/data/{i}", data)
    buf = io.BytesIO(); P(buf, protocol=2).dump(sd if wrap == "none" else {wrap: sd, "epoch": 3}); z.writestr("archive/data.pkl", buf.getvalue())
    z.writestr("archive/version", "3\n")
