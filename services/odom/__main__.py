from services.odom.service import main

raise SystemExit(main())
