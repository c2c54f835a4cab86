from services.uplink.service import main

raise SystemExit(main())
