from services.record.service import main

raise SystemExit(main())
