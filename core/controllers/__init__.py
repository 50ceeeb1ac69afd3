"""Controllers on one interface (issue 37): api (the Controller base, its input and output),
paper (the paper's P and PD forms as controllers), registry (built-ins and the
``softarm.controllers`` entry points), procedure (a trial by any controller, under the same
rules). docs/controllers.md is the guide."""
