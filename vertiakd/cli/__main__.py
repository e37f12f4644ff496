"""``python -m vertiakd.cli``: the same command as the ``vertiakd`` console script."""

from vertiakd.cli import main

main()
