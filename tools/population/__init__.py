"""An independent truth path and a population evaluation of roadstream (issue 12 item 5).

Nothing here imports roadstream's simulator, kernels or road generator: the quarter car
(Eq. 3-5 of Qian et al. 2024 as printed, +cs_a), the road (ISO 8608 harmonic superposition,
and a measured profile) and the sensors are written anew, and integrated with
scipy.integrate.solve_ivp. roadstream is used only as a user uses it: its MCAP writer for the
input recording, its graphs (``config/replay.yaml``, ``config/reprocess.yaml``) through
``roadstream replay`` / ``roadstream identify``, and roadstream.analysis (PSD, ISO 8608 fit,
standard IRI, metrics M2-M4) as the measuring stick.

Modules, one job each:

    cars      the population of quarter cars (a deterministic function of a seed), seed ranges
    roads     ISO 8608 harmonic roads, routes with continuous class changes, the measured profile
    truth     the quarter car integrated with solve_ivp (DOP853), speed profiles
    sensors   accelerometers (anti-alias, noise, bias, scale), speed and GPS; the input MCAP
    drives    what each car drives (route, speed, sensors) as a function of its seed
    chain     runs roadstream's shipped graphs on a recording and reads what comes out
    scoring   metrics per drive and estimator, against the truth at the estimates' log times
    report    percentiles, worst cases, targets, POPULATION.md / population.json

docs/POPULATION.md describes the distributions and the seed ranges.
"""
