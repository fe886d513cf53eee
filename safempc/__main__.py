"""``python -m safempc``: the closed-loop demo on the inverted pendulum."""

from safempc.demo import main

raise SystemExit(main())
