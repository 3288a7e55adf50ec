from jaxbroncho.viewer.server import main

main()
