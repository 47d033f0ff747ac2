"""``python -m physlit_aug``: the same CLI as ``physlit-aug``."""

from physlit_aug.cli import main

raise SystemExit(main())
