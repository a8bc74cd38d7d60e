"""diffenv_cli: the ``diffenv`` command line and the benchmark harness.

This is the one package that imports both :mod:`diffenv` (rendering) and :mod:`fitting`
(material fitting); neither of those imports it. The entry point is
:func:`diffenv_cli.main.main` (``diffenv ...``, ``python -m diffenv_cli ...``); the
subcommands live in :mod:`~diffenv_cli.render`, :mod:`~diffenv_cli.fit`,
:mod:`~diffenv_cli.glsl` (``export-glsl`` and ``view``) and :mod:`~diffenv_cli.bench`; the
timing loop, tables and sweeps that ``diffenv bench`` and ``benchmarks/*.py`` share live in
:mod:`diffenv_cli.harness`.

Importing this package or building the parser imports neither JAX nor the libraries, so that
``diffenv --help`` starts fast: the subcommands import them inside their command functions.
(``main`` is not re-exported here: the name would shadow the :mod:`diffenv_cli.main` module.)
"""
