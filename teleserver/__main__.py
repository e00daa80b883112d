from teleserver.cli import main

raise SystemExit(main())
