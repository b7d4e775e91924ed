from fracture_reduction.cli import main

raise SystemExit(main())
