"""Model state round trips (the checkpoint file format is tested in test_model_faults.py)."""
from tacpromp_torch import TacProMPMixture


def test_loading_an_unfitted_state_keeps_the_number_of_components():
    """A Lightning checkpoint written before the fit ends holds the model's empty buffers:
    loading it must not turn the mixture into one of 0 components."""
    model = TacProMPMixture(3, seed=0)
    twin = TacProMPMixture(3, seed=0)
    twin.load_state_dict(model.state_dict())
    assert twin.n_components == 3 and not twin.fitted
