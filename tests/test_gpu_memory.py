"""gpu/memory.py MemoryBudget: one object counts the pools' bytes and releases the least recently
used parts, never those kept, until the total is within the limit (no GL needed)."""

from voxlight.gpu.memory import MemoryBudget, Pool


def test_the_least_recently_used_go_first_and_what_the_frame_keeps_stays():
    held = {("volume", "a"): 40, ("tf", "a", 1): 10, ("illum", "k"): 30, ("bake", "b"): 20}
    released = []

    def release(item):
        released.append(item)
        del held[item]

    def parts(kind):
        return lambda: [(i, n, lambda i=i: release(i)) for i, n in list(held.items()) if i[0] in kind]

    budget = MemoryBudget(70, prelit_bytes=8)
    budget.add(Pool(lambda: sum(n for i, n in held.items() if i[0] in ("volume", "tf")), parts(("volume", "tf"))))
    budget.add(Pool(lambda: 5))  # counted, never released here (frame targets)
    budget.add(Pool(lambda: sum(n for i, n in held.items() if i[0] in ("illum", "bake")), parts(("illum", "bake"))))
    assert budget.used == 105 and budget.illumination_bytes == 35 and budget.prelit_bytes == 8
    budget.use({("illum", "k")})
    budget.use({("volume", "a"), ("tf", "a", 1)})
    budget.enforce(keep={("volume", "a")})
    # never used first (the bake), then the illumination part used before the volume's TF
    assert released == [("bake", "b"), ("illum", "k")] and budget.used == 55
    assert budget.evictions == {"bake": 1, "illum": 1}
    budget.enforce(keep=set())
    assert released == [("bake", "b"), ("illum", "k")], "within the limit: nothing more goes"
