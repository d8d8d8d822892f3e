"""zebrajax: ZebraPose (CVPR 2022) in JAX/Flax.

Modules (imported on demand, so ``import zebrajax`` stays cheap):
  codes     class ids <-> bit planes / radix digits
  meshes    mesh loading, validation, midpoint upsampling
  encoding  hierarchical balanced 2-means surface codes and their .npz format
  encode    ``python -m zebrajax.encode`` over a BOP models folder
  bop       BOP dataset I/O and per-dataset facts
  demo      built-in demo objects generated in code
"""

__version__ = "0.1.0"
