from bench.control.loop import main

main()
