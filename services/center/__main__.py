from services.center.service import main

raise SystemExit(main())
