from zf3d.cli import main

raise SystemExit(main())
