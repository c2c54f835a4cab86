from services.replay.service import main

raise SystemExit(main())
