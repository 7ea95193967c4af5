import fastev
