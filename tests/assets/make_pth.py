import sys, types, pickle, zipfile, io, struct, collections
# A PyTorch-format checkpoint written without torch: the zip layout torch.save uses
# (archive/data.pkl + archive/data/<key>), with tensors rebuilt by
# torch._utils._rebuild_tensor_v2 from persistent storages.
torch = types.ModuleType("torch"); utils = types.ModuleType("torch._utils")
sys.modules["torch"] = torch; sys.modules["torch._utils"] = utils
def _rebuild_tensor_v2(*a): pass
utils._rebuild_tensor_v2 = _rebuild_tensor_v2
class FloatStorage: pass
FloatStorage.__module__ = "torch"; torch.FloatStorage = FloatStorage
_rebuild_tensor_v2.__module__ = "torch._utils"
class T:
    def __init__(self, key, shape, n): self.key, self.shape, self.n = key, shape, n
    def __reduce__(self):
        stride = []; s = 1
        for d in reversed(self.shape): stride.insert(0, s); s *= d
        return (_rebuild_tensor_v2, (("storage", FloatStorage, self.key, "cpu", self.n), 0, tuple(self.shape), tuple(stride), False, collections.OrderedDict()))
class P(pickle.Pickler):
    def persistent_id(self, obj):
        return obj if isinstance(obj, tuple) and len(obj) == 5 and obj[0] == "storage" else None
src, out = sys.argv[1], sys.argv[2]
# Input: a simple binary dump "name\tshape\n" + floats, written by the test.
tensors = []
with open(src, "rb") as f:
    while True:
        line = f.readline()
        if not line: break
        name, shape = line.decode().rstrip("\n").split("\t")
        shape = [int(x) for x in shape.split(",")] if shape else []
        n = 1
        for d in shape: n *= d
        data = f.read(4 * n)
        tensors.append((name, shape, n, data))
sd = collections.OrderedDict()
with zipfile.ZipFile(out, "w") as z:
    for i, (name, shape, n, data) in enumerate(tensors):
        sd[name] = T(str(i), shape, n)
        z.writestr(f"archive/data/{i}", data)
    buf = io.BytesIO(); P(buf, protocol=2).dump({"state_dict": sd, "epoch": 3}); z.writestr("archive/data.pkl", buf.getvalue())
    z.writestr("archive/version", "3\n")
