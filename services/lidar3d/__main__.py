from services.lidar3d.service import main

raise SystemExit(main())
