from services.fusion.service import main

raise SystemExit(main())
