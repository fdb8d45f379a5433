from ewbd.cli import main

raise SystemExit(main())
