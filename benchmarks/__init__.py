"""Benchmarks of cnet_env: every speed figure next to a reference measured in the same process.

Run everything with ``python -m benchmarks`` (``--quick`` for a smoke run, ``--only SECTION`` for some sections:
:data:`benchmarks.__main__.SECTIONS`); what each figure measures is its section's module docstring, the figures
themselves are ``docs/performance.md``'s. Scripts not part of the default run: ``benchmarks.profile_core``,
``benchmarks.attack`` and the other modules with a ``main``.
"""
