from services.camera.service import main

raise SystemExit(main())
