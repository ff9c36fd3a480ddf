"""The numerical core of rodfeed: pure, vectorised, no I/O.

Sensor correction (`sensors`), the kinematic chain (`kinematics`), rotations and Z-Y-Z
Euler angles (`rotations`), teaching data (`teaching`), the sector grid (`grid`), the
Kabsch fit (`kabsch`), the paper's compensation method (`paper`), the kinematic
identification (`identification`, its Jacobian and covariance in `linearisation`, the
uncertainty it leaves in `uncertainty`) with its residual GP (`residual`), the methods
built on them (`methods`; few poses in one region: `sector`; the pick among them:
`auto`, on the evidence of `crossval`; where a model may answer: `validity`), one query
on floats (`scalar`, and the predictors that take it: `paper_scalar`, `fitted_scalar`),
the plan of poses to teach (`planning`), what every method's models are (`protocols`),
each method as the registry holds it (`paper_fit`, `kinematic_gp_fit`, `local_fit`),
the table of all methods (`registry`), the model file format (`model_file`) and the
keys that sign it (`signing`), and the one JSON writer of rodfeed, which writes no NaN
and no infinity (`finite_json`). Files and sockets are the callers' business: this
package takes and returns text, arrays and models, and a rig's constants come in with
its configuration.

Error tree::

    CompensationError
    ├── InputError (ValueError)      an argument or value that cannot be used
    │   ├── TeachingDataError        a CSV row or header, with its line number
    │   ├── ModelFileError           a model file that is broken, for another rig, or
    │   │                            not signed by the configured key
    │   ├── KeyFileError             a key that is not the kind asked for (`signing`)
    │   ├── NonFiniteError           NaN or infinity where a file must hold a number
    │   │                            (`finite_json`, strict)
    │   └── UnfittableError          a teaching set that gives a method nothing to fit
    └── Refusal                      a query that cannot be answered, with a Reason
                                     (0x82 out of range, 0x84 no compensation, ...)
"""

from compensation.errors import (
    CompensationError,
    InputError,
    ModelFileError,
    Reason,
    Refusal,
    TeachingDataError,
    UnfittableError,
)

__all__ = [
    "CompensationError",
    "InputError",
    "ModelFileError",
    "Reason",
    "Refusal",
    "TeachingDataError",
    "UnfittableError",
]
