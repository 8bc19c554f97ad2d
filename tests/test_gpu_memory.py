"""gpu/memory.py MemoryBudget: one object counts the pools' bytes and releases the least recently
used parts, never those kept, until the total is within the limit (the first test needs no GL)."""

import numpy as np

from voxlight.gpu.memory import MemoryBudget, Pool


def test_the_least_recently_used_go_first_and_what_the_frame_keeps_stays():
    held = {("volume", "a"): 40, ("tf", "a", 1): 10, ("illum", "k"): 30, ("bake", "b"): 20}
    released = []

    def release(item):
        released.append(item)
        del held[item]

    def parts(kind):
        return lambda: [(i, n, lambda i=i: release(i)) for i, n in list(held.items()) if i[0] in kind]

    budget = MemoryBudget(70)
    budget.add(Pool(lambda: sum(n for i, n in held.items() if i[0] in ("volume", "tf")), parts(("volume", "tf"))))
    budget.add(Pool(lambda: 5))  # counted, never released here (frame targets)
    budget.add(Pool(lambda: sum(n for i, n in held.items() if i[0] in ("illum", "bake")), parts(("illum", "bake"))))
    assert budget.used == 105
    budget.use({("illum", "k")})
    budget.use({("volume", "a"), ("tf", "a", 1)})
    budget.enforce(keep={("volume", "a")})
    # never used first (the bake), then the illumination part used before the volume's TF
    assert released == [("bake", "b"), ("illum", "k")] and budget.used == 55
    assert budget.evictions == {"bake": 1, "illum": 1}
    budget.enforce(keep=set())
    assert released == [("bake", "b"), ("illum", "k")], "within the limit: nothing more goes"


def test_one_budget_evicts_across_kinds_a_volume_makes_room_for_another_volumes_illumination(renderer):
    """No pool keeps a share of its own: under a budget that holds everything but part of a volume
    nobody looked at since, that volume goes and both illumination states of the other stay (the
    illumination cache used to evict within half the budget: the first state went though the
    older volume could have)."""
    from voxlight.demo import demo_volume
    from voxlight.gpu.renderer import Renderer
    from voxlight.request import IlluminationParams, RenderRequest
    from voxlight.transfer import preset

    def frames(r):
        r.add_volume("w", demo_volume(48))
        r.add_volume("v", demo_volume(40))
        out = []
        for key, mode, tf in (("w", "diffuse", "CT-Bone"), ("v", "lao", "CT-Bone"), ("v", "lao", "CT-AAA")):
            out.append(r.render(key, RenderRequest(tf=preset(tf), mode=mode, width=32, height=32, converge=True,
                                                   illumination=IlluminationParams(lao_directions=4))).rgba)
        return out

    roomy = Renderer(renderer.config, ctx=renderer.ctx, memory_budget_bytes=1 << 30)
    try:
        pictures = frames(roomy)
        total, unseen = roomy.gpu_bytes(), roomy._volumes["w"].nbytes
        illumination = roomy._illumination.nbytes
    finally:
        roomy.close()
    budget = total - unseen // 2
    assert illumination > budget // 2, "the two states together exceed half the budget"
    r = Renderer(renderer.config, ctx=renderer.ctx, memory_budget_bytes=budget)
    try:
        assert all(np.array_equal(a, b) for a, b in zip(frames(r), pictures))
        assert r.gpu_bytes() <= budget and r._volumes["w"].gpu is None, "the volume nobody looked at went"
        evicted = r.stats()["evictions"]
        assert evicted.get("volume") == 1 and "illum" not in evicted and "bake" not in evicted, evicted
        assert r.stats()["cache"]["evictions"] == 0 and len(r._illumination.entries()) == 4, "both states stayed"
        misses = r.stats()["cache"]["misses"]
        again = r.render("v", RenderRequest(tf=preset("CT-Bone"), mode="lao", width=32, height=32, converge=True,
                                            illumination=IlluminationParams(lao_directions=4)))
        assert r.stats()["cache"]["misses"] == misses and np.array_equal(again.rgba, pictures[1])
    finally:
        r.close()
