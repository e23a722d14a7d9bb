"""One LIBERO task's env for the state-writing tools (make_goal_state.py, make_init_states.py):
a 64 px agentview is enough, since they save MuJoCo states, not images."""

import os


def open_task_env(benchmark_name, task_index):
    """(suite, task, env) of a LIBERO task: its benchmark object, task record and a
    soft-resetting OffScreenRenderEnv built from its BDDL file."""
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[benchmark_name]()
    task = suite.get_task(task_index)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_names=["agentview"], camera_heights=64,
                             camera_widths=64, hard_reset=False)
    return suite, task, env
