"""The two-host deployment check (`make deploy-check`): deploy/'s compose files run on two network namespaces."""
