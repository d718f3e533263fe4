"""The nodes' warm-up (lapnav.warmup) runs the depth and fusion stages once and keeps nothing of its simulated
scene: a node would otherwise hold the tissue scene (~120 MB) for its whole life."""

from __future__ import annotations

import gc
import weakref

from lapnav.sim.scene import make_scene
from lapnav.warmup import warm_depth, warm_fusion


def test_warm_up_drops_its_scene():
    make_scene.cache_clear()
    assert warm_depth() > 0 and warm_fusion() > 0
    assert make_scene.cache_info().currsize == 0
    gc.collect()
    # a scene cached by someone else before the warm-up stays cached (and is the same object)
    scene = make_scene(0)
    ref = weakref.ref(scene)
    warm_fusion()
    assert make_scene.cache_info().currsize == 1 and make_scene(0) is scene
    del scene
    make_scene.cache_clear()
    gc.collect()
    assert ref() is None
