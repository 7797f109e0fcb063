"""The navigation command from the planned route, as a car's router would give it to CILRS:
LEFT / RIGHT / STRAIGHT while approaching or crossing a junction, LANE_FOLLOW otherwise.

A junction is a node of the road graph with more than one road leaving it (MetaDrive's
intersections, T-junctions, roundabout exits, forks). The route's road out of that node turns
left or right by more than TURN_RAD between the end of the road before it and its own end, or
goes straight on.
"""
import math

LOOKAHEAD_M = 25.0    # the command is given this far before the junction
TURN_RAD = math.radians(20.0)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def turn_command(heading_change: float) -> str:
    """MetaDrive's 2-D map frame has its y axis mirrored against the rendered world: a heading
    that grows turns the car to the right as seen from its seat (steer < 0 in MetaDrive's
    actions)."""
    if heading_change > TURN_RAD:
        return "RIGHT"
    if heading_change < -TURN_RAD:
        return "LEFT"
    return "STRAIGHT"


class Route:
    """The ego car's planned route (MetaDrive's navigation checkpoints) as a list of roads."""

    def __init__(self, vehicle):
        nav = vehicle.navigation
        graph = nav.map.road_network.graph
        cps = list(nav.checkpoints)
        self.roads = list(zip(cps[:-1], cps[1:]))
        self.lanes = [graph[a][b][0] for a, b in self.roads]
        self.lengths = [lane.length for lane in self.lanes]
        self.total = sum(self.lengths)
        self.index = {road: i for i, road in enumerate(self.roads)}
        # For each road that leaves a junction: the command for it.
        self.junction = {}
        for i, ((a, _), lane) in enumerate(zip(self.roads, self.lanes)):
            if len(graph[a]) > 1:
                before = self.lanes[i - 1].heading_theta_at(self.lanes[i - 1].length) if i > 0 \
                    else lane.heading_theta_at(0.0)
                self.junction[i] = turn_command(_wrap(lane.heading_theta_at(lane.length) - before))
        self._last = 0

    def _where(self, vehicle):
        """(road index, metres along it) of the car; the last known road when it is off the route."""
        a, b, _ = vehicle.lane_index
        i = self.index.get((a, b))
        if i is None or i < self._last:  # off the route, or a lane matched backwards
            i = self._last
        self._last = i
        long, _ = self.lanes[i].local_coordinates(vehicle.position)
        return i, min(max(long, 0.0), self.lengths[i])

    def completion(self, vehicle) -> float:
        i, long = self._where(vehicle)
        return (sum(self.lengths[:i]) + long) / self.total if self.total > 0 else 0.0

    def command(self, vehicle) -> str:
        i, long = self._where(vehicle)
        if i in self.junction:              # crossing it
            return self.junction[i]
        ahead = self.lengths[i] - long      # metres to the end of this road
        j = i + 1
        while j < len(self.roads) and ahead <= LOOKAHEAD_M:
            if j in self.junction:
                return self.junction[j]
            ahead += self.lengths[j]
            j += 1
        return "LANE_FOLLOW"
