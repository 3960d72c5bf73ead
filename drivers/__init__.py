"""The only code that talks to hardware. Each device splits a pure codec from its transport."""
