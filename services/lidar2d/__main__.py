from services.lidar2d.service import main

raise SystemExit(main())
