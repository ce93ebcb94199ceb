import batloc


def test_public_api_resolves():
    for name in batloc.__all__:
        assert getattr(batloc, name) is not None, name
