from services.vision.service import main

raise SystemExit(main())
