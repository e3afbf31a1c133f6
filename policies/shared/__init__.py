"""Pieces that learned policies share, so that three of them do not each rebuild them:

- observation.py: an observation as network input arrays (height map, mask), torch only on request;
- graph.py: the visible connectivity graph from the observation's point cloud (voxels, farthest-point
  sampling, radius edges), as the paper's graph branch takes it.

Text encoders come here too when the first learned policy needs one (docs/learned_policies.md).
Everything here is numpy; torch is imported only by the functions that return tensors.
"""
