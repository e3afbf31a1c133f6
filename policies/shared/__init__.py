"""Pieces that learned policies share, so that each policy does not rebuild them:

- observation.py: an observation as network input arrays (height map, mask), torch only on request;
- graph.py: the visible connectivity graph from the observation's point cloud (voxels, farthest-point
  sampling, radius edges), as the paper's graph branch takes it;
- edge_gnn.py: the frozen edge GNN whose node features the graph tokens carry;
- text.py: the frozen text encoders (`minilm`, `clip`) behind one interface;
- blocks.py: small network blocks (point heads, the place head told its pick);
- hardware.py: the CPU's kind (model, vector width) and whether it computes bf16 natively.

Importing this package imports no torch; the modules that need it import it themselves.
"""
