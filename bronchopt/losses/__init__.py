"""Every training and refinement loss, as pure functions of `(prediction, target)`.

- `render`: depth similarity (`1 - MS-SSIM` of normalised depth, the robust log-depth loss), shared by
  the refiner and pose training;
- `sdf`: the refiner's SDF barrier;
- `pose`: the pose networks' loss (direction, rotation, magnitude, render term, sequence weights);
- `infonce`: the encoder's contrastive loss;
- `depth`: the depth network's scale-invariant loss;
- `gan`: the CycleGAN losses (LSGAN, cycle, identity, the structure term).
"""
