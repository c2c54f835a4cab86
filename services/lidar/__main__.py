from services.lidar.service import main

raise SystemExit(main())
