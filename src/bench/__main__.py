from bench.run.app import main

main()
