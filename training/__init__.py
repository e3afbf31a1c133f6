"""The home of demonstration datasets and training of learned policies (docs/learned_policies.md).

It may import tasks/ (to roll out the oracle for demonstrations) and policies/ (the networks it trains);
neither tasks/, policies/ nor benchmark/ may import it (tests/test_layering.py), so that an evaluation
never depends on training code. Nothing is here yet: the first learned policy brings its dataset.
"""
