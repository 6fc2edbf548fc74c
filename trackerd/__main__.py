from trackerd.cli import main

raise SystemExit(main())
