"""
Every estimator's values pinned on small runs: the gradient, return estimate and ESS after ``learn()``, the
parameters it ends at and the statistics logged at its last iteration, on an LQG run and a cart-pole run whose
episodes terminate early, plus offline steps (an integer and ``"auto"``) on the LQG.

The literals below were produced by commit e39a2ec (before the estimation at (buffer, theta) became one object
shared by the gradient, the return estimate and the trust bound), with ``OMP_NUM_THREADS=1``. The non-control-variate
estimators must reproduce them exactly; the control-variate ones (CV, PDCV and the bound of ``"auto"``) now share
one projection on the mixture control variates per fold between gradient and return, which changes rounding only.
"""

import warnings
from typing import Any

import numpy as np
import pytest
from stable_baselines3.common.logger import KVWriter, Logger

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")
KEYS = (
    "train/return_estimate", "train/return_se", "train/ess", "train/grad_norm", "train/bound", "train/offline_steps",
    "train/weights_mean", "train/theta_0",
)  # fmt: skip
#: the relative tolerance of the control-variate values (a shared factorisation changes rounding)
RTOL = 1e-12


class Capture(KVWriter):
    """Keeps the last table the logger wrote."""

    def __init__(self) -> None:
        self.last: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.last = dict(key_values)

    def close(self) -> None:
        pass


def lqg_sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}], [[-0.2], [-0.4]], episodes_per_pair=4, seed=1)


def cartpole_sources() -> TrajectoryDataset:
    tasks = [
        {"masscart": 1.01, "length": 0.505, "max_episode_steps": 40},
        {"masscart": 0.99, "length": 0.495, "max_episode_steps": 40},
    ]
    return collect_dataset(CARTPOLE, tasks, [[0.05, 0.0, 1.1, 0.0], [-0.05, 0.05, 0.9, 0.0]], episodes_per_pair=3, seed=2)


def run(env: str, sources: TrajectoryDataset, name: str, extra: dict[str, Any], budget: int) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"estimator": name, "seed": 0, "optimizer": "sgd", **extra}
    if name in ("GPOMDP", "REINFORCE"):
        for key in ("n_min", "ess_min", "offline_steps"):
            kwargs.pop(key, None)
        kwargs["batch_episodes"] = 4
    model = MISGPOMDP(env, sources=None if name in ("GPOMDP", "REINFORCE") else sources, **kwargs)
    capture = Capture()
    model.set_logger(Logger(None, [capture]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(budget, log_interval=1)
    estimate, error = model.estimate_return()
    return {
        "theta": model.get_policy_params().tolist(),
        "gradient": model.estimate_gradient().tolist(),
        "return": [estimate, error],
        "ess": model.effective_sample_size(),
        "logged": {key: float(value) for key, value in capture.last.items() if key in KEYS},
        "n_updates": model._n_updates,
    }


LQG_SETTINGS: dict[str, Any] = {"learning_rate": 1e-5, "n_min": 3, "policy_kwargs": {"theta_init": [-0.1]}, "horizon": 8}
CARTPOLE_SETTINGS: dict[str, Any] = {
    "learning_rate": 1e-3, "n_min": 3, "ess_min": 6, "policy_kwargs": {"theta_init": [0.0, 0.0, 1.0, 0.0]}, "horizon": 40,
}  # fmt: skip
CASES: dict[str, tuple[str, Any, dict[str, Any], int, tuple[str, ...]]] = {
    "lqg": (LQG, lqg_sources, {**LQG_SETTINGS, "ess_min": 8}, 6 * 3 * 8, ESTIMATORS),
    "cartpole": (CARTPOLE, cartpole_sources, CARTPOLE_SETTINGS, 5 * 3 * 40, ESTIMATORS),
    "lqg_auto": (
        LQG,
        lqg_sources,
        {**LQG_SETTINGS, "ess_min": 8, "offline_steps": "auto"},
        4 * 3 * 8,
        ("MIS", "PD-MIS", "CV", "PDCV"),
    ),
    "lqg_steps3": (
        LQG,
        lqg_sources,
        {**LQG_SETTINGS, "ess_min": 4, "offline_steps": 3},
        4 * 3 * 8,
        ("MIS", "PD-MIS", "CV", "PDCV"),
    ),
}


def assert_matches(actual: Any, expected: Any, exact: bool, where: str) -> None:
    if isinstance(expected, dict):
        assert set(actual) == set(expected), where
        for key in expected:
            assert_matches(actual[key], expected[key], exact, f"{where}/{key}")
    elif exact:
        assert np.array_equal(np.asarray(actual), np.asarray(expected)), (where, actual, expected)
    else:
        np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=0, err_msg=where)


@pytest.mark.parametrize("case", list(CASES))
def test_the_estimates_are_those_of_e39a2ec(case: str) -> None:
    env, make_sources, settings, budget, names = CASES[case]
    sources = make_sources()
    for name in names:
        exact = name not in ("CV", "PDCV")
        assert_matches(run(env, sources, name, settings, budget), PINNED[case][name], exact, f"{case}/{name}")


# Produced by commit e39a2ec (see the module docstring).
PINNED: dict[str, dict[str, dict[str, Any]]] = {
    "lqg": {
        "IS": {
            "theta": [-0.09758471343827686],
            "gradient": [172.80947690939098],
            "return": [-27.942554427759347, 11.590842538128749],
            "ess": 16.115856270129896,
            "logged": {
                "train/return_estimate": -28.14918540819323,
                "train/return_se": 11.783324538694286,
                "train/ess": 16.139274491351625,
                "train/weights_mean": 0.41851956111240296,
                "train/grad_norm": 134.31379638948675,
                "train/theta_0": -0.09758471343827686,
            },
            "n_updates": 3,
        },
        "PD-IS": {
            "theta": [-0.10914398262055593],
            "gradient": [-432.15262862577435],
            "return": [-32.89514667806414, 11.638504205338903],
            "ess": 16.02515196803914,
            "logged": {
                "train/return_estimate": -34.37230484935091,
                "train/return_se": 12.279273232661549,
                "train/ess": 16.024721804429383,
                "train/weights_mean": 0.41926107478407987,
                "train/grad_norm": 368.1634725803477,
                "train/theta_0": -0.10914398262055593,
            },
            "n_updates": 3,
        },
        "MIS": {
            "theta": [-0.12586320313617907],
            "gradient": [-950.225473388815],
            "return": [-91.56804907680109, 35.97004191871717],
            "ess": 9.864556247419538,
            "logged": {
                "train/return_estimate": -99.69751403650892,
                "train/return_se": 33.303446953069184,
                "train/ess": 11.585032879540442,
                "train/weights_mean": 1.010523945482934,
                "train/grad_norm": 883.704992168968,
                "train/theta_0": -0.12586320313617907,
            },
            "n_updates": 3,
        },
        "PD-MIS": {
            "theta": [-0.1508747269492954],
            "gradient": [-805.6196026375073],
            "return": [-44.76931988084265, 8.594927133418459],
            "ess": 5.363404475736179,
            "logged": {
                "train/return_estimate": -116.36975608341618,
                "train/return_se": 35.70220958583941,
                "train/ess": 11.975548764551366,
                "train/weights_mean": 0.9894897582827433,
                "train/grad_norm": 3432.686490697281,
                "train/theta_0": -0.1508747269492954,
            },
            "n_updates": 2,
        },
        "CV": {
            "theta": [-0.07458775338443653],
            "gradient": [776.9986698606599],
            "return": [-144.6208498796347, 40.12324799113761],
            "ess": 5.558797670175905,
            "logged": {
                "train/return_estimate": -126.3465572100348,
                "train/return_se": 29.977076590206813,
                "train/ess": 9.441373970576596,
                "train/weights_mean": 1.0041470517980808,
                "train/grad_norm": 1181.0045209602122,
                "train/theta_0": -0.07458775338443653,
            },
            "n_updates": 2,
        },
        "PDCV": {
            "theta": [-0.1400597453715046],
            "gradient": [-1267.3376475700225],
            "return": [-95.22840759928258, 24.406935511043294],
            "ess": 6.970041151969245,
            "logged": {
                "train/return_estimate": -112.05311674382281,
                "train/return_se": 25.690895882228972,
                "train/ess": 10.905510579002051,
                "train/weights_mean": 1.0614233227055558,
                "train/grad_norm": 3307.1349440402564,
                "train/theta_0": -0.1400597453715046,
            },
            "n_updates": 2,
        },
        "GPOMDP": {
            "theta": [-0.10209470270233402],
            "gradient": [74.72619264764361],
            "return": [-70.11339164911259, 33.26998331462207],
            "ess": 4.0,
            "logged": {
                "train/return_estimate": -70.11339164911259,
                "train/return_se": 33.26998331462207,
                "train/ess": 4.0,
                "train/weights_mean": 1.0,
                "train/grad_norm": 63.07201427436359,
                "train/theta_0": -0.10209470270233402,
            },
            "n_updates": 3,
        },
        "REINFORCE": {
            "theta": [-0.07065100181614108],
            "gradient": [1281.8821549574538],
            "return": [-77.21078991247114, 36.62799310682176],
            "ess": 4.0,
            "logged": {
                "train/return_estimate": -77.21078991247114,
                "train/return_se": 36.62799310682176,
                "train/ess": 4.0,
                "train/weights_mean": 1.0,
                "train/grad_norm": 1323.159195264233,
                "train/theta_0": -0.07065100181614108,
            },
            "n_updates": 3,
        },
    },
    "cartpole": {
        "IS": {
            "theta": [-0.03358878733879682, 0.28500639233866665, 1.0576418050618206, -0.1498780537178787],
            "gradient": [0.5132597862231839, 1.0969048733977482, -0.7236152844935414, -2.50352268892658],
            "return": [4.232038879228303, 1.268459023647761],
            "ess": 17.029443835817315,
            "logged": {
                "train/return_estimate": 4.223940729727659,
                "train/return_se": 1.280922627524057,
                "train/ess": 16.909849481448756,
                "train/weights_mean": 0.3912210730284241,
                "train/grad_norm": 2.8401468480619756,
                "train/theta_0": -0.03358878733879682,
            },
            "n_updates": 5,
        },
        "PD-IS": {
            "theta": [-0.021246341777013067, -0.13287487449942778, 1.0030497462405348, 0.11356183665820697],
            "gradient": [-7.420092251367911, -2.740273612160586, 4.726196741385998, -5.487781333875151],
            "return": [37.28091982769838, 4.631049322819788],
            "ess": 0.8782013845768587,
            "logged": {
                "train/return_estimate": 34.747216280408416,
                "train/return_se": 4.24157044283041,
                "train/ess": 1.2640442027515761,
                "train/weights_mean": 1.6145742854025948,
                "train/grad_norm": 72.80287058032943,
                "train/theta_0": -0.021246341777013067,
            },
            "n_updates": 2,
        },
        "MIS": {
            "theta": [-0.09637358664839202, -0.13577429551456915, 1.0032756097094064, 0.05324192365776413],
            "gradient": [-24.477204394194196, -4.528859926129458, 7.513770292685494, 5.150215888370162],
            "return": [36.78760352619297, 6.195018600366525],
            "ess": 14.236096451713275,
            "logged": {
                "train/return_estimate": 35.9023403177131,
                "train/return_se": 5.347851432720407,
                "train/ess": 16.12768805519709,
                "train/weights_mean": 1.1944913331606388,
                "train/grad_norm": 36.31618129904865,
                "train/theta_0": -0.09637358664839202,
            },
            "n_updates": 4,
        },
        "PD-MIS": {
            "theta": [-0.01598730662457338, -0.1332186988652461, 1.0098631554247826, 0.1480206654809526],
            "gradient": [-9.530541430141422, -34.90595211410596, 9.419899565169676, 42.15962200344745],
            "return": [43.678968254330236, 9.187203349973787],
            "ess": 1.7215410579154575,
            "logged": {
                "train/return_estimate": 38.024001070496446,
                "train/return_se": 3.9383420336641204,
                "train/ess": 8.961486435260163,
                "train/weights_mean": 1.2873697337493948,
                "train/grad_norm": 87.03477068496746,
                "train/theta_0": -0.01598730662457338,
            },
            "n_updates": 2,
        },
        "CV": {
            "theta": [-0.022676070553846597, -0.07383942155463531, 1.013738610017191, 0.1297484595760661],
            "gradient": [-2.2988708516706993, -8.857749325200679, 2.232161723087282, 8.123540549013072],
            "return": [29.301282576429006, 3.658754264099251],
            "ess": 8.627797739336193,
            "logged": {
                "train/return_estimate": 30.080062809606233,
                "train/return_se": 3.413763651349895,
                "train/ess": 9.464622858590348,
                "train/weights_mean": 1.2149449806470491,
                "train/grad_norm": 17.103944113096148,
                "train/theta_0": -0.022676070553846597,
            },
            "n_updates": 3,
        },
        "PDCV": {
            "theta": [-0.009482180434672348, -0.06500787015733375, 1.016896067054247, 0.15327372326647087],
            "gradient": [-1.2503456848626167, -6.228412898190079, 1.4675141693130207, 13.306180176213958],
            "return": [26.979265567106665, 3.5673958965235313],
            "ess": 9.114643446179272,
            "logged": {
                "train/return_estimate": 26.376930904463975,
                "train/return_se": 2.793209469224759,
                "train/ess": 10.472670145040329,
                "train/weights_mean": 1.0940967140882953,
                "train/grad_norm": 19.466200960470754,
                "train/theta_0": -0.009482180434672348,
            },
            "n_updates": 4,
        },
        "GPOMDP": {
            "theta": [-0.0013523949546965222, -0.12057297659703597, 1.005873092667409, 0.1757731712846112],
            "gradient": [1.1721604198323351e-15, 1.830761938447896e-15, 3.7233392128147793e-16, 2.7167710435708467e-15],
            "return": [33.102824143031945, 0.0],
            "ess": 4.0,
            "logged": {
                "train/return_estimate": 33.102824143031945,
                "train/return_se": 0.0,
                "train/ess": 4.0,
                "train/weights_mean": 1.0,
                "train/grad_norm": 3.499303756065324e-15,
                "train/theta_0": -0.0013523949546965222,
            },
            "n_updates": 3,
        },
        "REINFORCE": {
            "theta": [-2.5439226552663028e-05, -0.1685519806114869, 1.000406886559537, 0.21995584962792591],
            "gradient": [-0.559738570476236, 2.2206786453214287, 2.2797238921316167, 6.399868586325487],
            "return": [32.76325323201428, 0.3395709110176677],
            "ess": 4.0,
            "logged": {
                "train/return_estimate": 32.76325323201428,
                "train/return_se": 0.3395709110176677,
                "train/ess": 4.0,
                "train/weights_mean": 1.0,
                "train/grad_norm": 6.960689499161989,
                "train/theta_0": -2.5439226552663028e-05,
            },
            "n_updates": 3,
        },
    },
    "lqg_auto": {
        "MIS": {
            "theta": [-0.36364962787216937],
            "gradient": [-1.7345019447562748],
            "return": [-2.2300439558910674, 1.3938045647142978],
            "ess": 10.267316602542742,
            "logged": {
                "train/return_estimate": -77.82775197677992,
                "train/return_se": 37.5380349786716,
                "train/offline_steps": 10.0,
                "train/bound": -4.687083760650809,
                "train/ess": 5.267661991013247,
                "train/weights_mean": 1.0869760379389652,
                "train/grad_norm": 1035.171863157075,
                "train/theta_0": -0.36364962787216937,
            },
            "n_updates": 2,
        },
        "PD-MIS": {
            "theta": [-0.37922569172197396],
            "gradient": [2.3886108973973332],
            "return": [-2.8894343075085462, 1.261055602706435],
            "ess": 9.03062888410333,
            "logged": {
                "train/return_estimate": -151.23745533911963,
                "train/return_se": 55.71772402714913,
                "train/offline_steps": 10.0,
                "train/bound": -5.857551408820882,
                "train/ess": 6.298934811029119,
                "train/weights_mean": 1.1848756588918528,
                "train/grad_norm": 1654.7862042322595,
                "train/theta_0": -0.37922569172197396,
            },
            "n_updates": 1,
        },
        "CV": {
            "theta": [-0.4326109032249241],
            "gradient": [-5.152607036808463],
            "return": [-4.355251230813203, 1.654784461276229],
            "ess": 8.856209066191486,
            "logged": {
                "train/return_estimate": -126.3465572100348,
                "train/return_se": 29.977076590206813,
                "train/offline_steps": 10.0,
                "train/bound": -8.571121316776507,
                "train/ess": 9.441373970576596,
                "train/weights_mean": 1.0041470517980808,
                "train/grad_norm": 1181.0045209602122,
                "train/theta_0": -0.4326109032249241,
            },
            "n_updates": 2,
        },
        "PDCV": {
            "theta": [-0.35237629810209403],
            "gradient": [-0.2295981558678617],
            "return": [-3.362297964557184, 1.054902942841015],
            "ess": 9.6312086217812,
            "logged": {
                "train/return_estimate": -135.13525652777156,
                "train/return_se": 38.7795801476494,
                "train/offline_steps": 10.0,
                "train/bound": -8.347285069400463,
                "train/ess": 6.298934811029119,
                "train/weights_mean": 1.1848756588918528,
                "train/grad_norm": 698.8395931102007,
                "train/theta_0": -0.35237629810209403,
            },
            "n_updates": 1,
        },
    },
    "lqg_steps3": {
        "MIS": {
            "theta": [-0.08176262219078373],
            "gradient": [1395.9420898021935],
            "return": [-91.79578862114404, 41.21733299957864],
            "ess": 5.5358893592066245,
            "logged": {
                "train/return_estimate": -113.03103262067138,
                "train/return_se": 49.6986288801939,
                "train/offline_steps": 3.0,
                "train/ess": 6.912727041687938,
                "train/weights_mean": 1.0328302199604165,
                "train/grad_norm": 253.10064845266706,
                "train/theta_0": -0.08176262219078373,
            },
            "n_updates": 2,
        },
        "PD-MIS": {
            "theta": [-0.18289345438088003],
            "gradient": [-672.1348419726293],
            "return": [-46.56260587323638, 16.178663623592826],
            "ess": 5.632307129032434,
            "logged": {
                "train/return_estimate": -67.18395682865429,
                "train/return_se": 22.872216421127604,
                "train/offline_steps": 3.0,
                "train/ess": 4.800789508800496,
                "train/weights_mean": 1.0187924745392054,
                "train/grad_norm": 987.6601615653434,
                "train/theta_0": -0.18289345438088003,
            },
            "n_updates": 2,
        },
        "CV": {
            "theta": [-0.06121257512607031],
            "gradient": [158.13794169713196],
            "return": [-79.89240389169167, 39.16873051064245],
            "ess": 6.423520328487541,
            "logged": {
                "train/return_estimate": -128.23014791721485,
                "train/return_se": 33.5481956628587,
                "train/offline_steps": 3.0,
                "train/ess": 6.681596713450081,
                "train/weights_mean": 0.9946070703759518,
                "train/grad_norm": 1251.7312501372037,
                "train/theta_0": -0.06121257512607031,
            },
            "n_updates": 2,
        },
        "PDCV": {
            "theta": [-0.11111568314339636],
            "gradient": [-276.60626246281015],
            "return": [-62.58317930915091, 14.873906833521195],
            "ess": 7.388970928742806,
            "logged": {
                "train/return_estimate": -95.0253399401546,
                "train/return_se": 32.93760254784731,
                "train/offline_steps": 3.0,
                "train/ess": 6.933792045064263,
                "train/weights_mean": 1.0347334455418578,
                "train/grad_norm": 275.2594789831472,
                "train/theta_0": -0.11111568314339636,
            },
            "n_updates": 2,
        },
    },
}
