"""The per-frame transforms that run inside the jitted train step (`data.device_transforms`).

The loader (`pipeline.FrameLoader`) still draws every random crop and does the cheap parts
(reading, resizing, the keypoint, the slot of each object); it sends the uncropped image
with its crop's sampling tables (`transforms.crop_tables`) and the cropped label map as slot
ids (`transforms.slot_map`). `finish` then does the per-pixel work on the accelerator: the
bilinear crop (`transforms.lerp_taps` on each row's taps, TF's order of operations) and the soft masks
(`visual_tokens.label_masks`). Same random draws, same values as the host path
(`data.device_transforms=False`): tests/test_data_pipeline.py checks them equal. Why: on the
host they are about half the loader's time per sample (sim_256's oat samples: 2.0-2.5 ms ->
1.2-1.3 ms on one CPU thread, BENCHMARKS.md), and session 29's GPU runs waited for the
loader. On the GPU they are a gather and a one-hot mean, a rounding error beside the step.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

from oat_jax import visual_tokens
from oat_jax.data import hdf5
from oat_jax.data import transforms

Batch = dict[str, jax.Array]


def crop_images(images: jax.Array, crop_y: jax.Array, crop_x: jax.Array,
                crop_w: jax.Array) -> jax.Array:
    """Each row's own bilinear crop, rounded to uint8 as `transforms.to_uint8`.

    Args:
      images: `(B, H, W, 3)` uint8.
      crop_y, crop_x: `(B, 2, n)` int32 source rows / columns (`transforms.crop_tables`).
      crop_w: `(B, 2, n)` float32 weights (y; x).
    Returns:
      `(B, n, n, 3)` uint8.
    """
    def one(image, y, x, w):   # one row's taps: the reference's own lerp
        return transforms.lerp_taps(image, y[0], y[1], w[0], x[0], x[1], w[1], xp=jnp)
    return transforms.to_uint8(jax.vmap(one)(images, crop_y, crop_x, crop_w), xp=jnp)


def finish(batch: Batch, *, n_slots: int, grid_hw: Sequence[int]) -> Batch:
    """The loader's batch as the model wants it: `images` cropped (when it sent crop
    tables), `object_masks` `(B, N, Hp*Wp)` float32 from `slot_map` (when it sent one); the
    other keys pass through."""
    out = dict(batch)
    if "crop_y" in out:
        out["images"] = crop_images(out.pop("images"), out.pop("crop_y"), out.pop("crop_x"),
                                    out.pop("crop_w"))
    if "slot_map" in out:
        out["object_masks"] = visual_tokens.label_masks(
            out.pop("slot_map"), n_slots, grid_hw, num_labels=n_slots,
            first_object=hdf5.SEG_FIRST_OBJECT, background=hdf5.SEG_BACKGROUND, xp=jnp)
    return out


__all__ = ["finish", "crop_images"]
