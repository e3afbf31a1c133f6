"""Learned policies, one package each: ``policies/learned/<name>/``.

Each package has a light ``configuration.py`` (the policy class the registry names, its options and
PolicyInfo, ``needs_checkpoint = True``; imports no torch) and a heavy ``modeling.py`` (the torch network),
which ``from_checkpoint`` imports when a checkpoint is loaded. Shared pieces are in policies/shared/;
demonstrations and training are in the top-level training/ package, which the harness never imports.
docs/learned_policies.md has the details. No learned policy is in the repository yet.
"""
